// SAC updates over MPI ranks: `mpirun -np R bench_mpi [options]` times updates of one agent with every rank taking
// `--share` rows of the global batch (R * share rows), and prints, from rank 0, the median time of an update over
// the repeats (the slowest rank's), updates/s, rows/s, the bytes each rank all-reduces per update, the number of
// MPI calls, and the time inside MPI_Allreduce. Agents: the DART example agents (pprl, aux, pointnet; clouds like
// the tasks') and the paper-size ones (paper-pprl, paper-aux; 800-point clouds). Each rank's part runs in
// --shards parts (default: the agent's 8 shards divided among the ranks, so that every world size computes the
// numbers of one process with 8 shards at the same global batch). Run each rank on one thread
// (OMP_NUM_THREADS=1) to compare ranks with cores.
//
//   bench_mpi [--agent pprl|aux|pointnet|paper-pprl|paper-aux] [--share ROWS] [--updates N] [--repeats K]
//             [--shards S] [--precision fp32|bf16]
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "../../bench/agent_batches.hpp"
#include "../../bench/cpu_info.hpp"
#include "agents.hpp"
#include "cli.hpp"
#include "pprl/mpi/mpi.hpp"

using namespace pprl;
using namespace pprl::rl;

namespace {

struct Options {
  std::string agent = "pprl", precision = "fp32";
  int share = 128, updates = 10, repeats = 5, shards = 0;
};

template <class SacT>
int time_updates(mpi::World& world, const Options& o, SacT& sac, const typename SacT::Batch& batch) {
  const int R = world.size();
  sac.set_collective(&world);
  sac.update(batch);  // warm the workspaces
  sac.update(batch);
  world.reset_stats();
  std::vector<double> per_update;
  for (int k = 0; k < o.repeats; ++k) {
    world.barrier();
    const auto t0 = std::chrono::steady_clock::now();
    for (int u = 0; u < o.updates; ++u) sac.update(batch);
    double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::vector<std::uint64_t> all(static_cast<std::size_t>(R));  // every rank's time, as bits: the slowest counts
    std::uint64_t bits = 0;
    std::memcpy(&bits, &secs, sizeof secs);
    world.allgather(bits, all);
    for (auto b : all) {
      double s = 0;
      std::memcpy(&s, &b, sizeof s);
      secs = std::max(secs, s);
    }
    per_update.push_back(secs / o.updates);
  }
  std::sort(per_update.begin(), per_update.end());
  const double med = per_update[per_update.size() / 2];
  const auto& st = world.stats();
  const double n = static_cast<double>(o.repeats) * o.updates;
  if (world.rank() == 0) {
    std::printf("agent %s, %s, %d rank(s) x %d rows (global batch %d), %d shard(s) per rank, %d thread(s) per rank\n",
                o.agent.c_str(), o.precision.c_str(), R, o.share, R * o.share, sac.config.shards,
                pprl::default_threads());
    std::printf("  update: median %.2f ms (min %.2f, max %.2f) over %d x %d updates: %.2f updates/s, %.0f rows/s\n",
                1e3 * med, 1e3 * per_update.front(), 1e3 * per_update.back(), o.repeats, o.updates, 1.0 / med,
                R * o.share / med);
    std::printf("  all-reduced per update: %.0f bytes (%.3f MB) in %.1f MPI_Allreduce + %.1f MPI_Allgather calls; "
                "%.3f ms per update in MPI_Allreduce (rank 0, waiting included)\n",
                static_cast<double>(st.bytes) / n, static_cast<double>(st.bytes) / n / 1e6,
                static_cast<double>(st.allreduces) / n, static_cast<double>(st.gathers) / n,
                1e3 * st.allreduce_seconds / n);
    std::size_t critic = 0, actor = 0;
    auto count = [](std::size_t& n) {
      return [&n](const std::string&, auto& p) { n += static_cast<std::size_t>(p.value.size()); };
    };
    sac.encoder.for_each_param(count(critic));
    sac.q1.for_each_param(count(critic));
    sac.q2.for_each_param(count(critic));
    sac.actor.for_each_param(count(actor));
    std::printf("  gradients all-reduced: %zu values (encoder + critics), %zu (actor)\n", critic, actor);
    std::fflush(stdout);
  }
  return 0;
}

template <class SacT>
void set_shards(SacT& sac, const Options& o, int R) {
  sac.config.shards = o.shards > 0 ? o.shards : std::max(1, sac.config.shards / R);
}

}  // namespace

int main(int argc, char** argv) {
  mpi::Session session(argc, argv);
  mpi::World world;
  Options o;
  CLI::App app{"Times SAC updates over MPI ranks (mpirun -np R bench_mpi ...).", "bench_mpi"};
  auto agents = dart_env::cli::encoder_names();
  agents.insert(agents.end(), {"paper-pprl", "paper-aux"});
  app.add_option("--agent", o.agent, "pprl, aux, pointnet (the DART agents) or paper-pprl, paper-aux")
      ->check(CLI::IsMember(agents));
  app.add_option("--share", o.share, "rows of the batch per rank")->check(CLI::Range(2, 1 << 20));
  app.add_option("--updates", o.updates, "updates per repeat")->check(CLI::Range(1, 1 << 20));
  app.add_option("--repeats", o.repeats, "repeats (the median is reported)")->check(CLI::Range(1, 1 << 20));
  app.add_option("--shards", o.shards, "parts of each rank's rows (0: the agent's 8 divided among the ranks)")
      ->check(CLI::Range(0, 1 << 20));
  dart_env::cli::add_precision(app, o.precision);
  if (const auto code = dart_env::cli::parse(app, argc, argv)) return *code;
  try {
    nn::set_matmul_precision(nn::parse_matmul_precision(o.precision));
    if (world.rank() == 0) {
      const auto cpu = bench::read_cpu_info();
      std::printf("CPU: %s (%s)\n", cpu.model.c_str(), cpu.isa.c_str());
    }
    const int R = world.size(), r = world.rank();
    const std::uint64_t seed = 100 + static_cast<std::uint64_t>(r);  // every rank its own rows
    if (o.agent.rfind("paper-", 0) == 0) {
      Rng init(1);
      if (o.agent == "paper-pprl") {
        SacConfig c;
        c.shards = 8;
        bench::PprlSac sac(c, CloudEncoder<bench::PaperNet, 6>(init, 2), init, 1);
        set_shards(sac, o, R);
        return time_updates(world, o, sac, bench::cloud_batch<bench::PprlSac>(o.share, seed));
      }
      SacConfig c;
      c.shards = 8;
      bench::AuxSac sac(c, AuxCloudEncoder<bench::PaperAuxNet, 6>(init, 2, 0.1), init, 1);
      set_shards(sac, o, R);
      return time_updates(world, o, sac, bench::cloud_batch<bench::AuxSac>(o.share, seed));
    }
    return dart_env::with_encoder(o.agent, [&](auto type, auto make) {
      using E = typename decltype(type)::type;
      Rng init(1);
      dart_env::Agent<E> sac(dart_env::sac_config(dart_env::Task::reach), make(init, 2), init, 3);
      set_shards(sac, o, R);
      return time_updates(world, o, sac, bench::task_like_batch<dart_env::Agent<E>>(o.share, seed));
    });
  } catch (const std::exception& e) {
    mpi::abort_job("bench_mpi", e.what());
  }
}
