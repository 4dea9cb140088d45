#pragma once
// Spreads independent work items (the clouds of a batch) over threads. With OpenMP (PPRL_HAVE_OPENMP, set by
// the CMake target when PPRL_OPENMP is on) it uses a dynamic schedule; without it, it runs serially. The first
// exception thrown by any item is rethrown on the calling thread after the loop.
//
// Steady state without allocation: libgomp ends the pool threads that a smaller team leaves idle and starts new
// ones (thread-local storage, stacks, every thread_local buffer grown again: heap allocations) when a larger
// team follows. So every parallel region of the library has the same team size, default_threads(), or is not
// opened at all (one work item, one thread): parallel_team() says which, and per-thread scratch is sized by it
// before the region and indexed by thread_index() inside it.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <exception>

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

namespace pprl {

namespace detail {
/// Set while a work item of parallel_for runs on its own inside an enclosing parallel region (a shard of a
/// sharded SAC update): the work inside it is serial, and thread_index() is 0 for it.
inline thread_local int serial_in_region = 0;
inline bool in_parallel() {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  return omp_in_parallel() != 0;
#else
  return false;
#endif
}
}  // namespace detail

/// Number of threads parallel_for uses when asked for 0 (the OpenMP default, or 1 without OpenMP).
inline int default_threads() {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  return omp_get_max_threads();
#else
  return 1;
#endif
}

/// Sets the calling thread's default_threads() (OpenMP's per-thread setting; nothing without OpenMP): a thread of
/// one's own (Trainer's actor) keeps its parallel_for calls to the threads it may use.
inline void set_default_threads(int n) {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  if (n > 0) omp_set_num_threads(n);
#else
  (void)n;
#endif
}

/// The number of threads parallel_for(n, num_threads, f) runs on: 1 when it runs serially on the calling thread
/// (n <= 1, one thread, inside a parallel region already, or no OpenMP), else the team size. thread_index() is
/// below it inside f.
inline int parallel_team(std::int64_t n, int num_threads = 0) {
  if (num_threads <= 0) num_threads = default_threads();
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  return n <= 1 || detail::in_parallel() ? 1 : num_threads;
#else
  (void)n;
  return 1;
#endif
}


/// Index of the calling thread in the current parallel team (0 outside a region, inside a work item that runs
/// serially within an enclosing region, or without OpenMP).
inline int thread_index() {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  return detail::serial_in_region ? 0 : omp_get_thread_num();
#else
  return 0;
#endif
}

/// Calls f(i) for i in [0, n) on up to num_threads threads (0: default_threads()). A single item, or a single
/// thread, runs on the calling thread without opening a parallel region; otherwise the team has exactly
/// num_threads threads (see above), even when n is smaller.
template <class F>
void parallel_for(std::int64_t n, int num_threads, F&& f) {
  if (parallel_team(n, num_threads) == 1) {
    // inside an enclosing region (no nested teams: they would allocate), the items run here with index 0
    const bool nested = detail::in_parallel();
    if (nested) ++detail::serial_in_region;
    struct Restore {
      bool on;
      ~Restore() {
        if (on) --detail::serial_in_region;
      }
    } restore{nested};
    for (std::int64_t i = 0; i < n; ++i) f(i);
    return;
  }
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  if (num_threads <= 0) num_threads = default_threads();
  std::exception_ptr error;
  std::atomic<bool> failed{false};
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads)
  for (std::int64_t i = 0; i < n; ++i) {
    try {
      f(i);
    } catch (...) {
      if (!failed.exchange(true)) error = std::current_exception();
    }
  }
  if (error) std::rethrow_exception(error);
#endif
}

/// Calls f() once on every thread of a team of the default size (or on the calling thread, with one thread,
/// inside a region already, or without OpenMP): for per-thread scratch that must be grown on every thread
/// before work items are dealt to them.
template <class F>
void on_every_thread(F&& f) {
  if (parallel_team(2) == 1) {
    f();
    return;
  }
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#pragma omp parallel num_threads(default_threads())
  f();
#endif
}

/// How many values of an element-wise pass one thread should get before a parallel region repays its cost.
inline constexpr std::int64_t kMinValuesPerThread = std::int64_t(1) << 16;

/// Calls f(begin, end) on contiguous chunks that cover [0, n), one chunk per thread of the team, with each
/// boundary a multiple of `granule`; or f(0, n) on the calling thread when n is below 2 * min_per_thread, when
/// there is one thread, or inside a parallel region already. For element-wise passes (activations, bias and
/// residual adds, per-row norms), whose results do not depend on where the range is cut as long as every chunk
/// starts at a multiple of the SIMD width they use.
template <class F>
void parallel_chunks(std::int64_t n, std::int64_t min_per_thread, std::int64_t granule, F&& f) {
  int team = parallel_team(n);
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  if (omp_in_parallel()) team = 1;
#endif
  if (team <= 1 || n < 2 * min_per_thread || granule <= 0) {
    if (n > 0) f(std::int64_t(0), n);
    return;
  }
  const std::int64_t units = (n + granule - 1) / granule;
  parallel_for(team, 0, [&](std::int64_t t) {
    const std::int64_t b = std::min(n, units * t / team * granule), e = std::min(n, units * (t + 1) / team * granule);
    if (e > b) f(b, e);
  });
}

}  // namespace pprl
