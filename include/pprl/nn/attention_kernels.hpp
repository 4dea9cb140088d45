#pragma once
// The per-head products of attention for float on AVX-512: the L x L scores Q K^T of one head, P V, and their
// gradients, on the shapes attention has (L tokens of a sample, one head's dh columns of the packed q/k/v rows).
// They are far too small for the blocked GEMM (a few hundred thousand multiply-adds each) and too many to pay
// its packing (B * heads of each): here one operand is broadcast element by element from any strides and the
// other read by rows, and a tile of up to 6 x 64 results stays in registers for the whole sum over k. The one
// operand that is not read by rows (K in the scores, V in dP) is transposed once per head into a scratch block.
// The row softmax and its backward are vector passes. MultiheadAttention takes this path for float when the
// build has AVX-512, Eigen's products otherwise (double, other ISAs); tests/test_attention_kernels.cpp checks
// each kernel against a plain loop and the attention's results on one path against the other.
#include <algorithm>
#include <array>
#include <cstdint>
#include <limits>
#include <utility>

#include "pprl/nn/gemm.hpp"

#if defined(__AVX512F__)
#include <immintrin.h>
#include <xsimd/xsimd.hpp>
#endif

namespace pprl::nn::detail {

/// The plain definition the kernels below are tested against: C(i, j) = alpha * sum_k A(i, k) B(k, j) with
/// A(i, k) = a[i * ars + k * acs], B(k, j) = b[k * ldb + j], C(i, j) = c[i * ldc + j]; i < m, j < n, k < kk.
template <class T>
void small_gemm_reference(int m, int n, int kk, const T* a, Eigen::Index ars, Eigen::Index acs, const T* b,
                          Eigen::Index ldb, T* c, Eigen::Index ldc, T alpha) {
  for (int i = 0; i < m; ++i)
    for (int j = 0; j < n; ++j) {
      T s = T(0);
      for (int k = 0; k < kk; ++k) s += a[i * ars + k * acs] * b[k * ldb + j];
      c[i * ldc + j] = alpha * s;
    }
}

#if defined(__AVX512F__)

/// The first min(n, 16) lanes (n >= 1).
inline __mmask16 lanes_mask(int n) { return static_cast<__mmask16>(n >= 16 ? 0xFFFF : (1u << n) - 1); }

inline constexpr int kSmallMR = 6;  // rows of a tile: 6 x 4 accumulators, 4 rows of B and a broadcast in 32 zmm
inline constexpr int kSmallNV = 4;  // 16-float vectors of a tile's row (64 columns)

template <int MR, int NV>
inline void small_tile(int kk, const float* a, Eigen::Index ars, Eigen::Index acs, const float* b, Eigen::Index ldb,
                       float* c, Eigen::Index ldc, __mmask16 last, float alpha) {
  __m512 acc[MR][NV];
#pragma GCC unroll 8
  for (int i = 0; i < MR; ++i)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[i][v] = _mm512_setzero_ps();
  for (int k = 0; k < kk; ++k) {
    const float* bk = b + k * ldb;
    __m512 bv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV - 1; ++v) bv[v] = _mm512_loadu_ps(bk + 16 * v);
    bv[NV - 1] = _mm512_maskz_loadu_ps(last, bk + 16 * (NV - 1));
    const float* ak = a + k * acs;
#pragma GCC unroll 8
    for (int i = 0; i < MR; ++i) {
      const __m512 av = _mm512_set1_ps(ak[i * ars]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[i][v] = _mm512_fmadd_ps(av, bv[v], acc[i][v]);
    }
  }
  const __m512 al = _mm512_set1_ps(alpha);
#pragma GCC unroll 8
  for (int i = 0; i < MR; ++i) {
#pragma GCC unroll 4
    for (int v = 0; v < NV - 1; ++v) _mm512_storeu_ps(c + i * ldc + 16 * v, _mm512_mul_ps(al, acc[i][v]));
    _mm512_mask_storeu_ps(c + i * ldc + 16 * (NV - 1), last, _mm512_mul_ps(al, acc[i][NV - 1]));
  }
}

using SmallTileFn = void (*)(int, const float*, Eigen::Index, Eigen::Index, const float*, Eigen::Index, float*,
                             Eigen::Index, __mmask16, float);

template <int... I>
constexpr std::array<SmallTileFn, sizeof...(I)> small_tile_table(std::integer_sequence<int, I...>) {
  return {&small_tile<I / kSmallNV + 1, I % kSmallNV + 1>...};
}

/// small_gemm_reference's product, tile by tile (m, n, kk >= 0; any strides; C may not overlap A or B).
inline void small_gemm(int m, int n, int kk, const float* a, Eigen::Index ars, Eigen::Index acs, const float* b,
                       Eigen::Index ldb, float* c, Eigen::Index ldc, float alpha) {
  static constexpr auto table = small_tile_table(std::make_integer_sequence<int, kSmallMR * kSmallNV>{});
  for (int j0 = 0; j0 < n; j0 += 16 * kSmallNV) {
    const int nn = std::min(16 * kSmallNV, n - j0), nv = (nn + 15) / 16;
    const __mmask16 last = lanes_mask(nn - 16 * (nv - 1));
    for (int i0 = 0; i0 < m; i0 += kSmallMR) {
      const int mr = std::min(kSmallMR, m - i0);
      table[(mr - 1) * kSmallNV + (nv - 1)](kk, a + i0 * ars, ars, acs, b + j0, ldb, c + i0 * ldc + j0, ldc, last,
                                            alpha);
    }
  }
}

/// The columns of a rows x cols block (row stride ld) as the rows of dst (row stride ldd >= rows rounded up to 16;
/// the lanes past `rows` are written as zeros).
inline void transpose_block(const float* src, Eigen::Index ld, int rows, int cols, float* dst, Eigen::Index ldd) {
  for (int r0 = 0; r0 < rows; r0 += 16)
    for (int c0 = 0; c0 < cols; c0 += 16)
      transpose_runs(src + r0 * ld + c0, ld, std::min(16, rows - r0), std::min(16, cols - c0), dst + c0 * ldd + r0,
                     ldd, 16);
}

/// The softmax of one row of n scores in place. Entries at -inf become exactly 0. Returns false, leaving the
/// row as it was, when every entry is -inf (a query that may attend to no key).
inline bool softmax_row(float* p, int n) {
  using V = xsimd::batch<float, xsimd::avx512f>;
  const __m512 ninf = _mm512_set1_ps(-std::numeric_limits<float>::infinity());
  __m512 mx = ninf;
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = lanes_mask(n - j);
    mx = _mm512_max_ps(mx, _mm512_mask_loadu_ps(ninf, m, p + j));
  }
  const float row_max = _mm512_reduce_max_ps(mx);
  if (row_max == -std::numeric_limits<float>::infinity()) return false;
  const __m512 vmax = _mm512_set1_ps(row_max);
  __m512 sum = _mm512_setzero_ps();
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = lanes_mask(n - j);
    const __m512 x = _mm512_maskz_loadu_ps(m, p + j);
    const __mmask16 live = _mm512_mask_cmp_ps_mask(m, x, ninf, _CMP_NEQ_OQ);
    const __m512 e = _mm512_maskz_mov_ps(live, static_cast<__m512>(xsimd::exp(V(_mm512_sub_ps(x, vmax)))));
    sum = _mm512_add_ps(sum, e);
    _mm512_mask_storeu_ps(p + j, m, e);
  }
  const __m512 vsum = _mm512_set1_ps(_mm512_reduce_add_ps(sum));
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = lanes_mask(n - j);
    _mm512_mask_storeu_ps(p + j, m, _mm512_div_ps(_mm512_maskz_loadu_ps(m, p + j), vsum));
  }
  return true;
}

/// The softmax's backward on one row, in place: dp <- scale * p * (dp - sum_j dp_j p_j). With `dropped` (the
/// probabilities after dropout), dp is first taken through the dropout: keep_scale where dropped != 0, else 0.
inline void softmax_backward_row(float* dp, const float* p, const float* dropped, float keep_scale, int n,
                                 float scale) {
  __m512 dot = _mm512_setzero_ps();
  const __m512 ks = _mm512_set1_ps(keep_scale);
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = lanes_mask(n - j);
    __m512 g = _mm512_maskz_loadu_ps(m, dp + j);
    if (dropped) {
      const __mmask16 kept =
          _mm512_mask_cmp_ps_mask(m, _mm512_maskz_loadu_ps(m, dropped + j), _mm512_setzero_ps(), _CMP_NEQ_UQ);
      g = _mm512_maskz_mul_ps(kept, g, ks);
      _mm512_mask_storeu_ps(dp + j, m, g);
    }
    dot = _mm512_fmadd_ps(g, _mm512_maskz_loadu_ps(m, p + j), dot);
  }
  const __m512 vdot = _mm512_set1_ps(_mm512_reduce_add_ps(dot)), vs = _mm512_set1_ps(scale);
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = lanes_mask(n - j);
    const __m512 g = _mm512_maskz_loadu_ps(m, dp + j), pj = _mm512_maskz_loadu_ps(m, p + j);
    _mm512_mask_storeu_ps(dp + j, m, _mm512_mul_ps(_mm512_mul_ps(pj, _mm512_sub_ps(g, vdot)), vs));
  }
}

#endif  // __AVX512F__

}  // namespace pprl::nn::detail
