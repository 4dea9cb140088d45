#pragma once
// SIMD plumbing shared by the kernels: the default architecture tag, aligned buffers, lane bit masks, the
// structure-of-arrays xyz layout the kernels work on, and the one definition of squared distance that the SIMD
// kernels and their scalar references share (so both give bit-identical distances and identical indices).
#include <xsimd/xsimd.hpp>

#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

#if defined(__SSE2__)
#include <immintrin.h>
#endif

#include "pprl/cloud/batch.hpp"

namespace pprl::kernels {

/// The instruction set the kernels are compiled for (the best one the compiler flags allow).
using DefaultArch = xsimd::default_arch;

/// A std::vector whose storage is aligned for the widest SIMD loads.
template <class T>
using AlignedVector = std::vector<T, xsimd::aligned_allocator<T, 64>>;

/// a*b + c, fused when the target has FMA, exactly as xsimd::fma computes it on that target.
template <class T>
inline T fmadd(T a, T b, T c) {
#if defined(__FMA__) || defined(__AVX512F__)
  return std::fma(a, b, c);
#else
  return a * b + c;
#endif
}

/// The squared distance used by every kernel: fma(dz, dz, fma(dy, dy, dx * dx)).
template <class T>
inline T squared_distance(T dx, T dy, T dz) {
  return fmadd(dz, dz, fmadd(dy, dy, dx * dx));
}

/// SIMD a*b + c with the rounding of fmadd. xsimd 8.1 has no AVX-512 fma kernel (its generic fallback is a
/// separate multiply and add, which the compiler may or may not contract), so AVX-512 calls the intrinsic.
template <class T, class A>
inline xsimd::batch<T, A> fmadd(const xsimd::batch<T, A>& a, const xsimd::batch<T, A>& b,
                                const xsimd::batch<T, A>& c) {
#if defined(__AVX512F__)
  if constexpr (sizeof(xsimd::batch<T, A>) == 64) {
    if constexpr (std::is_same_v<T, float>)
      return _mm512_fmadd_ps(a, b, c);
    else
      return _mm512_fmadd_pd(a, b, c);
  }
#endif
#if defined(__FMA__) || defined(__AVX512F__)
  return xsimd::fma(a, b, c);
#else
  return a * b + c;
#endif
}

/// SIMD twin of squared_distance (same operations, same rounding).
template <class T, class A>
inline xsimd::batch<T, A> squared_distance(const xsimd::batch<T, A>& dx, const xsimd::batch<T, A>& dy,
                                           const xsimd::batch<T, A>& dz) {
  return fmadd(dz, dz, fmadd(dy, dy, dx * dx));
}

/// Bit l set when lane l of the mask is true.
template <class T, class A>
inline std::uint64_t bitmask(const xsimd::batch_bool<T, A>& m) {
  // (dispatched on the architecture, not on the register type: naming __m256 as a template argument makes GCC
  // warn that its attributes are ignored)
  if constexpr (std::is_base_of_v<xsimd::avx512f, A>) {  // the mask is an integer of one bit per lane
    return static_cast<std::uint64_t>(m.data);
#if defined(__AVX__)
  } else if constexpr (std::is_base_of_v<xsimd::avx, A> && std::is_same_v<T, float>) {
    return static_cast<std::uint64_t>(_mm256_movemask_ps(m.data));
  } else if constexpr (std::is_base_of_v<xsimd::avx, A> && std::is_same_v<T, double>) {
    return static_cast<std::uint64_t>(_mm256_movemask_pd(m.data));
#endif
#if defined(__SSE2__)
  } else if constexpr (std::is_base_of_v<xsimd::sse2, A> && std::is_same_v<T, float>) {
    return static_cast<std::uint64_t>(_mm_movemask_ps(m.data));
  } else if constexpr (std::is_base_of_v<xsimd::sse2, A> && std::is_same_v<T, double>) {
    return static_cast<std::uint64_t>(_mm_movemask_pd(m.data));
#endif
  } else {
    constexpr std::size_t L = xsimd::batch_bool<T, A>::size;
    alignas(64) bool lanes[L];
    m.store_unaligned(lanes);
    std::uint64_t bits = 0;
    for (std::size_t l = 0; l < L; ++l) bits |= static_cast<std::uint64_t>(lanes[l]) << l;
    return bits;
  }
}

/// Structure-of-arrays copy of a cloud's xyz, padded with +inf to a whole number of blocks of four SIMD
/// batches (the kernels unroll by four; padding lanes are never nearest, never farthest). Colours are not copied.
template <class T, class A = DefaultArch>
struct SoaXyz {
  static constexpr Index lanes = static_cast<Index>(xsimd::batch<T, A>::size);
  static constexpr Index block = 4 * lanes;
  AlignedVector<T> x, y, z;
  Index n = 0;         // real points
  Index padded = 0;    // n rounded up to a multiple of block

  /// Fills the arrays from a row-major cloud of any width (xyz are the first three values of a point).
  template <int Width, class S>
  void assign(CloudView<Width, S> cloud) {
    n = cloud.n;
    padded = (n + block - 1) / block * block;
    const auto inf = std::numeric_limits<T>::infinity();
    x.assign(static_cast<std::size_t>(padded), inf);
    y.assign(static_cast<std::size_t>(padded), inf);
    z.assign(static_cast<std::size_t>(padded), inf);
    for (Index i = 0; i < n; ++i) {
      const S* p = cloud.point(i);
      x[i] = static_cast<T>(p[0]);
      y[i] = static_cast<T>(p[1]);
      z[i] = static_cast<T>(p[2]);
    }
  }
};

}  // namespace pprl::kernels
