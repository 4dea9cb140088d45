#pragma once
// Spreads independent work items (the clouds of a batch) over threads. With OpenMP (PPRL_HAVE_OPENMP, set by
// the CMake target when PPRL_OPENMP is on) it uses a dynamic schedule; without it, it runs serially. The first
// exception thrown by any item is rethrown on the calling thread after the loop.
#include <cstdint>
#include <exception>
#include <mutex>

#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

namespace pprl {

/// Number of threads parallel_for uses when asked for 0 (the OpenMP default, or 1 without OpenMP).
inline int default_threads() {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  return omp_get_max_threads();
#else
  return 1;
#endif
}

/// Calls f(i) for i in [0, n) on up to num_threads threads (0: default_threads()).
template <class F>
void parallel_for(std::int64_t n, int num_threads, F&& f) {
  if (num_threads <= 0) num_threads = default_threads();
  if (n <= 1 || num_threads == 1) {
    for (std::int64_t i = 0; i < n; ++i) f(i);
    return;
  }
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  std::exception_ptr error;
  std::mutex error_mutex;
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads)
  for (std::int64_t i = 0; i < n; ++i) {
    try {
      f(i);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
    }
  }
  if (error) std::rethrow_exception(error);
#else
  for (std::int64_t i = 0; i < n; ++i) f(i);
#endif
}

}  // namespace pprl
