// Steady-state passes do not allocate (README, "Conventions"): this executable replaces the global operator new
// and delete (every variant) and, on glibc, malloc, calloc, realloc and the aligned allocators (Eigen and xsimd
// allocate with those directly), counts every allocation in a window on any thread (OpenMP workers included),
// and checks that the paper's encoder allocates nothing once warmed up: a batch-1 eval forward (acting) and a
// batch-8 train forward + backward with a cache (learning), with the default OpenMP team and, where that team
// is small, a team of 4 as well; and that a PPRL+Aux training step (the RL pass and the reconstruction pass
// through the shared encoder, then both backward) allocates nothing after the first, nor an nn::Frozen
// encoder's batch-1 forward once it has packed its weights.
//
// Which OpenMP thread runs which work item depends on timing (dynamic schedules), so a buffer that a thread
// grows lazily on its first item allocates later if that thread happened to get no item while warming up: on
// an idle machine this almost never shows, on a busy one it does. Every check here therefore runs while
// BusyCores keeps every core busy with spinning threads of its own, warm-up and counted passes alike, with the
// default team and teams of 4 and 8, and the counted passes are repeated; and the positive controls show that
// allocations on the OpenMP workers are counted, not only the main thread's.
//
// Under AddressSanitizer (scripts/test.sh's sanitizer stage leaves this test out; PPRL_SANITIZE_TESTS=all puts it
// in) the sanitizer owns malloc and operator new: nothing is replaced there and the counting checks are skipped.
// The passes still run, once each (reps), for the sanitizer to see them, and without the spinning load, which only
// serves the counts (it took 330 of the sanitizer stage's 400 s from the tests beside it).
#include <doctest/doctest.h>

#include <atomic>
#include <cmath>
#include <cerrno>
#include <cstddef>
#include <cstdlib>
#include <execinfo.h>
#include <unistd.h>
#include <new>
#include <thread>
#include <algorithm>
#include <cstdint>
#include <vector>

#include "cloud_gen.hpp"
#include "pprl/aux/reconstruction.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/nn/frozen.hpp"
#include "pprl/rl/encoders.hpp"
#include "sanitizer.hpp"

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

namespace {

std::atomic<long> g_allocations{0};
std::atomic<long> g_worker_allocations{0};  // those made on a thread other than the one that runs the tests
std::atomic<bool> g_counting{false};
thread_local bool t_main_thread = false;

// PPRL_ALLOC_TRACE=1: each counted allocation prints its call stack to stderr (to find which code allocated)
const bool g_trace = std::getenv("PPRL_ALLOC_TRACE") != nullptr;
thread_local bool t_in_trace = false;

inline void count_one() {
  if (!g_counting.load(std::memory_order_relaxed)) return;
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  if (!t_main_thread) g_worker_allocations.fetch_add(1, std::memory_order_relaxed);
  if (g_trace && !t_in_trace) {
    t_in_trace = true;  // backtrace itself may allocate on its first use
    void* frames[32];
    const int n = backtrace(frames, 32);
    backtrace_symbols_fd(frames, n, 2);
    static const char sep[] = "----\n";
    (void)!write(2, sep, sizeof(sep) - 1);
    t_in_trace = false;
  }
}

/// Allocations made (on any thread) while f runs.
template <class F>
long allocations_in(F&& f) {
  t_main_thread = true;
  g_allocations.store(0);
  g_worker_allocations.store(0);
  g_counting.store(true);
  f();
  g_counting.store(false);
  return g_allocations.load();
}

/// Keeps every core busy while it lives: one spinning thread per hardware thread, so that the OpenMP workers
/// are descheduled at arbitrary points and the work items of a dynamic schedule land on threads in ever other
/// orders (what a loaded machine does). The threads are started and joined outside the counted windows.
/// How many times a pass repeats: n where the allocations are counted, once under AddressSanitizer.
constexpr int reps(int n) {
#if defined(PPRL_TEST_ASAN)
  (void)n;
  return 1;
#else
  return n;
#endif
}

class BusyCores {
 public:
  BusyCores() {
#if !defined(PPRL_TEST_ASAN)  // nothing is counted there: no load needed
    const unsigned n = std::max(2u, std::thread::hardware_concurrency());
    for (unsigned i = 0; i < n; ++i)
      threads_.emplace_back([this] {
        std::uint64_t x = 1;
        while (!stop_.load(std::memory_order_relaxed)) x = x * 6364136223846793005ull + 1;
        sink_.fetch_add(x, std::memory_order_relaxed);
      });
#endif
  }
  BusyCores(const BusyCores&) = delete;
  BusyCores& operator=(const BusyCores&) = delete;
  ~BusyCores() {
    stop_.store(true);
    for (auto& t : threads_) t.join();
  }

 private:
  std::atomic<bool> stop_{false};
  std::atomic<std::uint64_t> sink_{0};
  std::vector<std::thread> threads_;
};

/// Runs f under the default OpenMP team and, where that is smaller, under teams of 4 and 8 (more threads than a
/// small machine's cores: workers that miss whole regions, more ways for items to land), restoring the default.
template <class F>
void for_each_team(F&& f) {
  f("default");
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  const int saved = omp_get_max_threads();
  for (const int team : {4, 8})
    if (saved < team) {
      omp_set_num_threads(team);
      f(team == 4 ? "4 threads" : "8 threads");
    }
  omp_set_num_threads(saved);
#endif
}

}  // namespace

#if !defined(PPRL_TEST_ASAN)
constexpr bool kCounting = true;
#if defined(__GNUC__) && !defined(__clang__)
// the replacement operator delete frees what the replacement operator new took from malloc
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
#endif

#if defined(__GLIBC__)
// glibc's own entry points: the replacements below count and forward to them.
extern "C" {
void* __libc_malloc(std::size_t);
void* __libc_calloc(std::size_t, std::size_t);
void* __libc_realloc(void*, std::size_t);
void* __libc_memalign(std::size_t, std::size_t);
void* malloc(std::size_t n) noexcept {
  count_one();
  return __libc_malloc(n);
}
void* calloc(std::size_t n, std::size_t size) noexcept {
  count_one();
  return __libc_calloc(n, size);
}
void* realloc(void* p, std::size_t n) noexcept {
  count_one();
  return __libc_realloc(p, n);
}
void* aligned_alloc(std::size_t alignment, std::size_t n) noexcept {
  count_one();
  return __libc_memalign(alignment, n);
}
int posix_memalign(void** out, std::size_t alignment, std::size_t n) noexcept {
  count_one();
  void* p = __libc_memalign(alignment, n);
  if (!p) return ENOMEM;
  *out = p;
  return 0;
}
}
namespace {
void* raw_malloc(std::size_t n) { return __libc_malloc(n); }  // uncounted: operator new counts itself
void* raw_aligned(std::size_t a, std::size_t n) { return __libc_memalign(a, n); }
}  // namespace
#else
namespace {
void* raw_malloc(std::size_t n) { return std::malloc(n); }
void* raw_aligned(std::size_t a, std::size_t n) { return std::aligned_alloc(a, (n + a - 1) / a * a); }
}  // namespace
#endif

namespace {
void* counted_new(std::size_t n) {
  count_one();
  return raw_malloc(n ? n : 1);
}
void* counted_new_aligned(std::size_t n, std::align_val_t al) {
  count_one();
  return raw_aligned(static_cast<std::size_t>(al), n ? n : 1);
}
}  // namespace

void* operator new(std::size_t n) {
  if (void* p = counted_new(n)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n) {
  if (void* p = counted_new(n)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t n, const std::nothrow_t&) noexcept { return counted_new(n); }
void* operator new[](std::size_t n, const std::nothrow_t&) noexcept { return counted_new(n); }
void* operator new(std::size_t n, std::align_val_t a) {
  if (void* p = counted_new_aligned(n, a)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t n, std::align_val_t a) {
  if (void* p = counted_new_aligned(n, a)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_new_aligned(n, a);
}
void* operator new[](std::size_t n, std::align_val_t a, const std::nothrow_t&) noexcept {
  return counted_new_aligned(n, a);
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t) noexcept { std::free(p); }
void operator delete(void* p, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete[](void* p, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete(void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::align_val_t) noexcept { std::free(p); }
void operator delete(void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept { std::free(p); }
void operator delete(void* p, std::align_val_t, const std::nothrow_t&) noexcept { std::free(p); }
void operator delete[](void* p, std::align_val_t, const std::nothrow_t&) noexcept { std::free(p); }
#else
constexpr bool kCounting = false;
#endif

using namespace pprl;
using namespace pprl::encoder;

namespace {

// The paper's encoder, as in the README ("The encoder"): the one robots run.
using PaperEncoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>,
                                       MiniPointNet<6, 384>, Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47,
                                       MaskedPadding>;

void check_zero(long n, const char* what) {
  INFO(what);
  if (kCounting)
    CHECK(n == 0);
  else
    MESSAGE("AddressSanitizer build: allocation counting skipped (", what, ": ", n, ")");
}

/// Runs the checks with the current OpenMP team.
void check_encoder_steady_state(PaperEncoder& enc, const char* team) {
  INFO("OpenMP team: ", team);
  // acting: one cloud of 800 points (50 patches), eval mode, no cache
  const auto one = test::make_uniform_batch<6>({800}, 3);
  nn::Mat<float> state1 = nn::Mat<float>::Constant(1, 47, 0.25f), out1(1, 768);
  for (int i = 0; i < reps(3); ++i) enc.forward(one.view(), state1, out1, nn::Mode::eval);
  const long acting = allocations_in([&] {
    for (int i = 0; i < reps(5); ++i) enc.forward(one.view(), state1, out1, nn::Mode::eval);
  });
  check_zero(acting, "batch-1 eval forward");
  CHECK(out1.allFinite());

  // learning: a ragged batch of 8 (padding in attention and pooling), train mode with a cache, then backward;
  // measured on the warm-up batch and on another batch of the same sizes in another order
  const auto a = test::make_uniform_batch<6>({800, 700, 640, 800, 752, 600, 800, 720}, 5);
  const auto b = test::make_uniform_batch<6>({720, 800, 600, 752, 800, 640, 700, 800}, 50);
  nn::Mat<float> state8 = nn::Mat<float>::Constant(8, 47, -0.5f), out8(8, 768);
  const nn::Mat<float> dout = nn::Mat<float>::Constant(8, 768, 1e-3f);
  PaperEncoder::Cache cache;
  auto step = [&](const CloudBatch<6>& batch) {
    enc.forward(batch.view(), state8, out8, nn::Mode::train, &cache);
    enc.backward(dout, cache);
  };
  for (int i = 0; i < reps(2); ++i) step(a);
  const long learning = allocations_in([&] {
    for (int i = 0; i < reps(2); ++i) step(a);
    step(b);
    step(a);
  });
  check_zero(learning, "batch-8 train forward + backward");
  CHECK(out8.allFinite());
}

}  // namespace

TEST_CASE("the paper's encoder allocates nothing in steady state (acting and training), on a busy machine") {
  Rng init(0);
  PaperEncoder enc(init, /*sampling seed*/ 1);
  BusyCores load;
  // a machine with one or two cores opens few or no parallel regions: a team of 4 as well
  for_each_team([&](const char* team) { check_encoder_steady_state(enc, team); });
  // bf16 matmul precision: the same packing buffers, so the same guarantee (the built-in backend; oneDNN's
  // primitives manage their own memory)
  if (nn::gemm_backend() == nn::GemmBackend::builtin) {
    nn::MatmulPrecisionScope bf16(nn::MatmulPrecision::bf16);
    check_encoder_steady_state(enc, "bf16");
  }
}

TEST_CASE("a frozen encoder (packed weights) acts without allocating after its first forward") {
  Rng init(4);
  const PaperEncoder enc(init, /*sampling seed*/ 1);
  nn::Frozen<PaperEncoder> frozen(enc);
  const auto one = test::make_uniform_batch<6>({800}, 3);
  nn::Mat<float> state = nn::Mat<float>::Constant(1, 47, 0.25f), out(1, 768);
  for (int i = 0; i < 2; ++i) frozen.forward(one.view(), state, out, nn::Mode::eval);  // the first packs
  check_zero(allocations_in([&] {
               for (int i = 0; i < reps(5); ++i) frozen.forward(one.view(), state, out, nn::Mode::eval);
             }),
             "frozen batch-1 eval forward");
  CHECK(out.allFinite());
}

TEST_CASE("a PPRL+Aux training step allocates nothing after the first, on a busy machine") {
  Rng init(3);
  aux::AuxPointPatchEncoder<PaperEncoder> model(init, /*seed*/ 2);  // dropout 0.1 everywhere, as the reference
  using Model = decltype(model);
  // ragged clouds, so that the sequences are padded; a second batch of the same sizes in another order
  const auto a = test::make_uniform_batch<6>({800, 656, 720, 592}, 8);
  const auto b = test::make_uniform_batch<6>({592, 800, 656, 720}, 9);
  nn::Mat<float> state = nn::Mat<float>::Constant(4, 47, 0.1f), out(4, 768);
  const nn::Mat<float> dout = nn::Mat<float>::Constant(4, 768, 1e-3f);
  Model::Encoder::Cache ec;
  Model::Reconstruction::Cache ac;
  double loss = 0;
  auto step = [&](const CloudBatch<6>& batch) {
    model.encoder.forward(batch.view(), state, out, nn::Mode::train, &ec);
    loss = model.aux.forward(model.encoder, batch.view(), nn::Mode::train, ac).total;
    model.encoder.backward(dout, ec);
    model.aux.backward(model.encoder, ac);
  };
  BusyCores load;
  for_each_team([&](const char* team) {
    INFO("OpenMP team: ", team);
    step(a);
    step(b);
    // repeated: under load, each round deals the Chamfer groups and the attention heads to the threads anew
    for (int round = 0; round < reps(4); ++round) {
      CAPTURE(round);
      const long n = allocations_in([&] {
        step(a);
        step(b);
        step(a);
      });
      check_zero(n, "PPRL+Aux train step");
    }
  });
  CHECK(std::isfinite(loss));
  CHECK(out.allFinite());
}

TEST_CASE("the encoder's sharded passes (SacConfig::shards) allocate nothing after the first, on a busy machine") {
  // what a sharded SAC update runs: each shard's clouds through its own copy of the encoder in stages, on the
  // team's threads, with the shards' BatchNorm statistics combined between the stages, forward and backward
  using Net = PointPatchEncoder<FarthestPointSampler<Ratio<1, 8>, RandomStart>, KnnGrouper<8, kernels::ShortCloud::repeat_nearest>,
                                MiniPointNet<6, 16, float, 8, 16, 32>, Transformer<16, 1, 2, 2>, nn::SequencePooling<16>, 3,
                                MaskedPadding>;
  using Enc = rl::CloudEncoder<Net, 6>;
  using Obs = rl::ObsBatch<6, 3>;
  constexpr int S = 3, K = Enc::sync_points;
  Rng init(4);
  const Enc master(init, 5);
  std::vector<Enc> copies(S, master);
  std::vector<Enc::Cache> caches(S);
  auto make = [](std::initializer_list<Index> sizes, std::uint64_t seed) {
    Obs o;
    const auto clouds = test::make_uniform_batch<6>(sizes, seed);
    for (Index i = 0; i < clouds.size(); ++i) o.clouds.push_back(clouds.view().cloud(i));
    o.batch = clouds.size();
    o.states = nn::Mat<float>::Constant(o.batch, 3, 0.2f);
    return o;
  };
  const std::vector<Obs> a = {make({40, 33, 48}, 11), make({25, 40}, 12), make({36, 29, 44}, 13)};
  const std::vector<Obs> b = {make({48, 40, 33}, 21), make({40, 25}, 22), make({29, 44, 36}, 23)};
  std::vector<nn::Mat<float>> out(S), dout(S);
  std::array<std::vector<nn::ChannelMoments>, K> mp;
  std::array<std::vector<nn::ChannelGradSums>, K> gp;
  std::array<nn::ChannelMoments, K> mb;
  std::array<nn::ChannelGradSums, K> gb;
  for (int k = 0; k < K; ++k) {
    mp[k].resize(S);
    gp[k].resize(S);
  }
  for (int s = 0; s < S; ++s) {
    out[s].resize(a[s].size(), Enc::output_width);
    dout[s] = nn::Mat<float>::Constant(a[s].size(), Enc::output_width, 1e-3f);
  }
  auto pass = [&](const std::vector<Obs>& obs) {
    for (int k = 0; k <= K; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        copies[s].forward_stage(k, obs[s], out[s], caches[s], k > 0 ? &mb[k - 1] : nullptr, k < K ? &mp[k][s] : nullptr);
      });
      if (k < K) nn::ChannelMoments::combine(mp[k].data(), S, mb[k]);
    }
    for (int k = 0; k <= K; ++k) {
      nn::parallel_shards(S, [&](std::int64_t s) {
        copies[s].backward_stage(k, dout[s], caches[s], k > 0 ? &gb[k - 1] : nullptr, k < K ? &gp[k][s] : nullptr);
      });
      if (k < K) nn::ChannelGradSums::combine(gp[k].data(), S, gb[k]);
    }
  };
  BusyCores load;
  for_each_team([&](const char* team) {
    INFO("OpenMP team: ", team);
    pass(a);
    pass(b);
    for (int round = 0; round < reps(3); ++round) {
      CAPTURE(round);
      const long n = allocations_in([&] {
        pass(a);
        pass(b);
      });
      check_zero(n, "sharded encoder passes");
    }
  });
  for (int s = 0; s < S; ++s) CHECK(out[s].allFinite());
}

TEST_CASE("the counter sees an allocation") {
  // the replacement is in effect (otherwise the zero checks above would prove nothing)
  static std::vector<int>* volatile sink = nullptr;  // volatile: the new/delete pair cannot be elided
  const long n = allocations_in([] {
    sink = new std::vector<int>(100);
    delete sink;
    sink = nullptr;
  });
  if (kCounting) {
    CHECK(n >= 2);
    CHECK(g_worker_allocations.load() == 0);  // all on the main thread
  } else {
    MESSAGE("AddressSanitizer build: allocation counting skipped");
  }
}

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
TEST_CASE("the counter sees allocations on the OpenMP workers") {
  // every worker of the default team (and of a team of 4) allocates once, the main thread not at all: a lazily
  // grown per-thread buffer on a worker, the failure this file guards against, would be counted
  for_each_team([](const char* team) {
    INFO("OpenMP team: ", team);
    const int threads = omp_get_max_threads();
    std::atomic<int> workers{0};
    auto region = [&] {
#pragma omp parallel num_threads(threads)
      {
        if (omp_get_thread_num() != 0) {
          auto* volatile p = new std::vector<int>(8);  // volatile: the pair cannot be elided
          delete p;
          workers.fetch_add(1);
        }
      }
    };
    region();  // the team's threads exist before the count (starting them allocates on the main thread)
    workers.store(0);
    const long n = allocations_in(region);
    if (kCounting) {
      CHECK(workers.load() == threads - 1);
      CHECK(g_worker_allocations.load() >= 2 * (threads - 1));  // the vector and its storage, per worker
      CHECK(n == g_worker_allocations.load());
    } else {
      MESSAGE("AddressSanitizer build: allocation counting skipped");
    }
  });
}
#endif
