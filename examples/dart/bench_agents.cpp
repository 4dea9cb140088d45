// One SAC update of the DART example agents (examples/dart/agents.hpp: small PPRL, PPRL+Aux, PointNet with
// 2 x 256 ELU heads) at batch 128 on clouds like the tasks' (104 to 144 points: up to 128 scene points plus 16
// target points, xyz in the tasks' normalised range, rgb in [0, 1]), on 1 and 2 threads, in FP32 and bf16
// matmuls, with the batch whole (shards 1: each product cut among the threads) and in 8 shards (each thread
// runs whole clouds; SacConfig::shards). Prints the CPU model. No DART: only the agents' types.
#include <benchmark/benchmark.h>

#if defined(_OPENMP)
#include <omp.h>
#else
inline int omp_get_max_threads() { return 1; }  // without OpenMP everything runs on one thread
inline void omp_set_num_threads(int) {}
#endif

#include "../../bench/agent_batches.hpp"
#include "../../bench/cpu_info.hpp"
#include "../../bench/gemm_mode.hpp"
#include "agents.hpp"

using namespace pprl;
using namespace pprl::dart_env;
using pprl::bench::task_like_batch;

namespace {

// range(0): threads; range(1): gemm mode (0 FP32, 1 bf16; bench/gemm_mode.hpp); range(2): SacConfig::shards
template <class Enc>
void BM_AgentUpdate(benchmark::State& state, const char* encoder) {
  const int threads = static_cast<int>(state.range(0));
  const int saved = omp_get_max_threads();
  omp_set_num_threads(threads);
  {
    bench::GemmMode mode(state, state.range(1));
    with_encoder(encoder, [&](auto type, auto make) {
      using E = typename decltype(type)::type;
      if constexpr (std::is_same_v<E, Enc>) {
        // one agent for every run of the benchmark (Google Benchmark calls this several times to size a run):
        // the workspaces are warm after the first updates, and a profile sees only steady-state updates
        static Rng init(1);
        static Agent<E> sac(sac_config(Task::reach), make(init, 2), init, 3);
        sac.config.shards = static_cast<int>(state.range(2));
        static const auto batch = task_like_batch<Agent<E>>(128, 4);
        sac.update(batch);  // warm the workspaces and this thread count's team
        sac.update(batch);
        for (auto _ : state) {
          auto info = sac.update(batch);
          benchmark::DoNotOptimize(info);
        }
        state.counters["updates/s"] =
            benchmark::Counter(static_cast<double>(state.iterations()), benchmark::Counter::kIsRate);
        state.counters["threads"] = threads;
        state.counters["shards"] = static_cast<double>(state.range(2));
      }
    });
  }
  omp_set_num_threads(saved);
}

void args(benchmark::internal::Benchmark* b) {
  for (int shards : {1, 8})
    for (int mode : {0, 1})
      for (int t : {1, 2}) b->Args({t, mode, shards});
  b->ArgNames({"threads", "gemm", "shards"})->Unit(benchmark::kMillisecond)->UseRealTime()->MinTime(2.0);
}
void BM_Update_PPRL(benchmark::State& s) { BM_AgentUpdate<PprlEncoder>(s, "pprl"); }
void BM_Update_PPRLAux(benchmark::State& s) { BM_AgentUpdate<AuxEncoder>(s, "aux"); }
void BM_Update_PointNet(benchmark::State& s) { BM_AgentUpdate<PointNetBaseline>(s, "pointnet"); }
BENCHMARK(BM_Update_PPRL)->Apply(args);
BENCHMARK(BM_Update_PPRLAux)->Apply(args);
BENCHMARK(BM_Update_PointNet)->Apply(args);

}  // namespace

BENCHMARK_MAIN();
