#pragma once
// Matrix products of the layers: C (row-major) = A B or C += A B, with A and B given by pointer and strides
// (so transposed operands need no copy). For float on AVX-512 a BLIS-style kernel is used: A and B are packed
// into cache blocks (KC x MC of A in panels of MR = 14 rows, KC x NC of B in panels of NR = 32 columns) and a
// 14 x 32 register-blocked micro-kernel (28 accumulators, one broadcast and two loads per k) does the FMAs; the
// row blocks of C are spread over OpenMP threads. Everything else goes through Eigen. Both are checked against a
// plain triple loop in tests/test_gemm.cpp.
#include <Eigen/Core>

#include <algorithm>
#include <cstdint>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// A strided matrix operand: element (i, j) is data[i * row_stride + j * col_stride].
template <class T>
struct Operand {
  const T* data;
  Eigen::Index row_stride, col_stride;
  T operator()(Eigen::Index i, Eigen::Index j) const { return data[i * row_stride + j * col_stride]; }
};

/// Plain triple-loop reference: C[M,N] (row stride ldc) = (accumulate ? C : 0) + A[M,K] B[K,N].
template <class T>
void gemm_reference(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C, Eigen::Index ldc,
                    bool accumulate) {
  for (Eigen::Index i = 0; i < M; ++i)
    for (Eigen::Index j = 0; j < N; ++j) {
      double s = accumulate ? static_cast<double>(C[i * ldc + j]) : 0.0;
      for (Eigen::Index k = 0; k < K; ++k) s += static_cast<double>(A(i, k)) * static_cast<double>(B(k, j));
      C[i * ldc + j] = static_cast<T>(s);
    }
}

namespace detail {

#if defined(__AVX512F__)
constexpr int kMR = 14, kNR = 32;
constexpr Eigen::Index kKC = 256, kMC = 14 * 12, kNC = 32 * 96;

// Packs rows [i0, i0+mc) x cols [k0, k0+kc) of A into MR-row panels, k-major within a panel; pads with zeros.
inline void pack_a(Operand<float> A, Eigen::Index i0, Eigen::Index mc, Eigen::Index k0, Eigen::Index kc, float* out) {
  for (Eigen::Index p = 0; p < mc; p += kMR) {
    const Eigen::Index rows = std::min<Eigen::Index>(kMR, mc - p);
    for (Eigen::Index k = 0; k < kc; ++k) {
      float* dst = out + (p / kMR) * kc * kMR + k * kMR;
      const float* src = A.data + (i0 + p) * A.row_stride + (k0 + k) * A.col_stride;
      Eigen::Index r = 0;
      for (; r < rows; ++r) dst[r] = src[r * A.row_stride];
      for (; r < kMR; ++r) dst[r] = 0.0f;
    }
  }
}

// Packs rows [k0, k0+kc) x cols [j0, j0+nc) of B into NR-column panels, k-major; pads with zeros.
inline void pack_b(Operand<float> B, Eigen::Index k0, Eigen::Index kc, Eigen::Index j0, Eigen::Index nc, float* out) {
  for (Eigen::Index q = 0; q < nc; q += kNR) {
    const Eigen::Index cols = std::min<Eigen::Index>(kNR, nc - q);
    float* panel = out + (q / kNR) * kc * kNR;
    if (B.col_stride == 1 && cols == kNR) {
      for (Eigen::Index k = 0; k < kc; ++k) {
        const float* src = B.data + (k0 + k) * B.row_stride + (j0 + q);
        _mm512_storeu_ps(panel + k * kNR, _mm512_loadu_ps(src));
        _mm512_storeu_ps(panel + k * kNR + 16, _mm512_loadu_ps(src + 16));
      }
    } else if (B.row_stride == 1) {  // B transposed in memory: walk each column contiguously
      for (Eigen::Index c = 0; c < kNR; ++c) {
        if (c < cols) {
          const float* src = B.data + k0 + (j0 + q + c) * B.col_stride;
          for (Eigen::Index k = 0; k < kc; ++k) panel[k * kNR + c] = src[k];
        } else {
          for (Eigen::Index k = 0; k < kc; ++k) panel[k * kNR + c] = 0.0f;
        }
      }
    } else {
      for (Eigen::Index k = 0; k < kc; ++k)
        for (Eigen::Index c = 0; c < kNR; ++c)
          panel[k * kNR + c] = c < cols ? B(k0 + k, j0 + q + c) : 0.0f;
    }
  }
}

// C tile (mr x nr valid of 14 x 32) (+)= Ap panel x Bp panel over kc.
inline void micro_kernel(Eigen::Index kc, const float* __restrict ap, const float* __restrict bp, float* c,
                         Eigen::Index ldc, int mr, int nr, bool load_c) {
  __m512 acc[kMR][2];
  for (int i = 0; i < kMR; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_ps();
  for (Eigen::Index k = 0; k < kc; ++k) {
    const __m512 b0 = _mm512_loadu_ps(bp + k * kNR);
    const __m512 b1 = _mm512_loadu_ps(bp + k * kNR + 16);
    const float* a = ap + k * kMR;
#define PPRL_GEMM_ROW(i)                               \
  {                                                    \
    const __m512 av = _mm512_set1_ps(a[i]);            \
    acc[i][0] = _mm512_fmadd_ps(av, b0, acc[i][0]);    \
    acc[i][1] = _mm512_fmadd_ps(av, b1, acc[i][1]);    \
  }
    PPRL_GEMM_ROW(0) PPRL_GEMM_ROW(1) PPRL_GEMM_ROW(2) PPRL_GEMM_ROW(3) PPRL_GEMM_ROW(4) PPRL_GEMM_ROW(5)
    PPRL_GEMM_ROW(6) PPRL_GEMM_ROW(7) PPRL_GEMM_ROW(8) PPRL_GEMM_ROW(9) PPRL_GEMM_ROW(10) PPRL_GEMM_ROW(11)
    PPRL_GEMM_ROW(12) PPRL_GEMM_ROW(13)
#undef PPRL_GEMM_ROW
  }
  if (mr == kMR && nr == kNR) {
    for (int i = 0; i < kMR; ++i) {
      float* row = c + i * ldc;
      if (load_c) {
        acc[i][0] = _mm512_add_ps(acc[i][0], _mm512_loadu_ps(row));
        acc[i][1] = _mm512_add_ps(acc[i][1], _mm512_loadu_ps(row + 16));
      }
      _mm512_storeu_ps(row, acc[i][0]);
      _mm512_storeu_ps(row + 16, acc[i][1]);
    }
    return;
  }
  const __mmask16 m0 = static_cast<__mmask16>(nr >= 16 ? 0xFFFF : (1u << nr) - 1);
  const __mmask16 m1 = static_cast<__mmask16>(nr >= 32 ? 0xFFFF : nr > 16 ? (1u << (nr - 16)) - 1 : 0);
  for (int i = 0; i < mr; ++i) {
    float* row = c + i * ldc;
    if (load_c) {
      acc[i][0] = _mm512_add_ps(acc[i][0], _mm512_maskz_loadu_ps(m0, row));
      acc[i][1] = _mm512_add_ps(acc[i][1], _mm512_maskz_loadu_ps(m1, row + 16));
    }
    _mm512_mask_storeu_ps(row, m0, acc[i][0]);
    _mm512_mask_storeu_ps(row + 16, m1, acc[i][1]);
  }
}

// Per-thread packing buffers (grow once).
inline std::vector<float>& pack_buffer(int which) {
  thread_local std::vector<float> buffers[2];
  return buffers[which];
}

inline void gemm_avx512(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<float> A, Operand<float> B, float* C,
                        Eigen::Index ldc, bool accumulate) {
  if (K == 0) {
    if (!accumulate)
      for (Eigen::Index i = 0; i < M; ++i) std::fill(C + i * ldc, C + i * ldc + N, 0.0f);
    return;
  }
  std::vector<float>& bpack = pack_buffer(1);
  bpack.resize(static_cast<std::size_t>(kKC * ((std::min(kNC, N) + kNR - 1) / kNR * kNR)));
  const Eigen::Index mblocks = (M + kMC - 1) / kMC;
  [[maybe_unused]] int threads = 1;
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  // one row block: no parallel region; more: a team of the default size even when there are fewer blocks
  // (pprl/core/parallel.hpp: a team of another size makes libgomp end and restart pool threads, which allocates)
  if (!omp_in_parallel() && mblocks > 1) threads = omp_get_max_threads();
#endif
  for (Eigen::Index jc = 0; jc < N; jc += kNC) {
    const Eigen::Index nc = std::min(kNC, N - jc);
    for (Eigen::Index pc = 0; pc < K; pc += kKC) {
      const Eigen::Index kc = std::min(kKC, K - pc);
      const bool load_c = accumulate || pc > 0;
      pack_b(B, pc, kc, jc, nc, bpack.data());
      const float* bp_all = bpack.data();
      auto do_block = [&](Eigen::Index mb) {
        const Eigen::Index ic = mb * kMC, mc = std::min(kMC, M - ic);
        std::vector<float>& apack = pack_buffer(0);
        if (apack.size() < static_cast<std::size_t>(kMC * kKC)) apack.resize(static_cast<std::size_t>(kMC * kKC));
        pack_a(A, ic, mc, pc, kc, apack.data());
        for (Eigen::Index jr = 0; jr < nc; jr += kNR) {
          const int nr = static_cast<int>(std::min<Eigen::Index>(kNR, nc - jr));
          const float* bp = bp_all + (jr / kNR) * kc * kNR;
          for (Eigen::Index ir = 0; ir < mc; ir += kMR) {
            const int mr = static_cast<int>(std::min<Eigen::Index>(kMR, mc - ir));
            micro_kernel(kc, apack.data() + (ir / kMR) * kc * kMR, bp, C + (ic + ir) * ldc + jc + jr, ldc, mr, nr,
                         load_c);
          }
        }
      };
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
      if (threads > 1) {
#pragma omp parallel num_threads(threads)
        {
          // every thread of the team grows its A panel buffer now, whether or not it gets a block this time,
          // so that which thread gets which block later never decides whether a call allocates
          std::vector<float>& apack = pack_buffer(0);
          if (apack.size() < static_cast<std::size_t>(kMC * kKC)) apack.resize(static_cast<std::size_t>(kMC * kKC));
#pragma omp for schedule(static)
          for (Eigen::Index mb = 0; mb < mblocks; ++mb) do_block(mb);
        }
        continue;
      }
#endif
      for (Eigen::Index mb = 0; mb < mblocks; ++mb) do_block(mb);
    }
  }
}
#endif

}  // namespace detail

/// C[M,N] (row-major with row stride ldc) = A B, or C += A B when accumulate.
template <class T>
void gemm(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C, Eigen::Index ldc,
          bool accumulate) {
  if (M == 0 || N == 0) return;
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    // the 14 x 32 micro-kernel pads a thin product to whole tiles (an N = 1 output layer would do 32 times its
    // work): thin shapes go to Eigen's matrix-vector and small-matrix kernels. A long reduction with few
    // columns (the weight gradient of a narrow input layer, K = every point of the batch) stays here: Eigen's
    // blocking buffers for it would come from the heap on every call, and the padding costs little beside K.
    if (M >= 8 && (N >= 16 || (K >= 1024 && M * N * K >= (Eigen::Index(1) << 18)))) {
      detail::gemm_avx512(M, N, K, A, B, C, ldc, accumulate);
      return;
    }
  }
#endif
  // Eigen with each operand mapped in its own storage order (a transposed operand is a column-major map), so
  // that its matrix-vector and small-matrix kernels read memory contiguously. Serially: Eigen's own OpenMP GEMM
  // allocates its blocking buffers on every call and opens teams whose size depends on the shape (see
  // pprl/core/parallel.hpp), and the thin products that come here are small. Eigen reads the thread count from
  // this thread's OpenMP setting, restored on return (unless the program fixed it with Eigen::setNbThreads).
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  struct SerialEigen {
    int saved = omp_get_max_threads();
    SerialEigen() {
      if (saved != 1) omp_set_num_threads(1);
    }
    ~SerialEigen() {
      if (saved != 1) omp_set_num_threads(saved);
    }
  } serial_eigen;
#endif
  using OS = Eigen::OuterStride<>;
  using RMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using CMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor>;
  Eigen::Map<RMat, 0, OS> c(C, M, N, OS(ldc));
  auto product = [&](const auto& a, const auto& b) {
    if (accumulate)
      c.noalias() += a * b;
    else
      c.noalias() = a * b;
  };
  auto with_b = [&](const auto& a) {
    if (B.col_stride == 1)
      product(a, Eigen::Map<const RMat, 0, OS>(B.data, K, N, OS(B.row_stride)));
    else if (B.row_stride == 1)
      product(a, Eigen::Map<const CMat, 0, OS>(B.data, K, N, OS(B.col_stride)));
    else
      product(a, RMat::NullaryExpr(K, N, [&](Eigen::Index i, Eigen::Index j) { return B(i, j); }).eval());
  };
  if (A.col_stride == 1)
    with_b(Eigen::Map<const RMat, 0, OS>(A.data, M, K, OS(A.row_stride)));
  else if (A.row_stride == 1)
    with_b(Eigen::Map<const CMat, 0, OS>(A.data, M, K, OS(A.col_stride)));
  else
    with_b(RMat::NullaryExpr(M, K, [&](Eigen::Index i, Eigen::Index j) { return A(i, j); }).eval());
}

/// y (=|+=) x W^T for row-major x [M, K], W [N, K] (any Eigen expression with data() and outerStride()).
template <class T, class X, class W, class Y>
void matmul_nt(const X& x, const W& w, Y& y, bool accumulate = false) {
  gemm<T>(x.rows(), w.rows(), x.cols(), {x.data(), x.outerStride(), 1}, {w.data(), 1, w.outerStride()}, y.data(),
          y.outerStride(), accumulate);
}
/// y (=|+=) x W for row-major x [M, K], W [K, N].
template <class T, class X, class W, class Y>
void matmul_nn(const X& x, const W& w, Y& y, bool accumulate = false) {
  gemm<T>(x.rows(), w.cols(), x.cols(), {x.data(), x.outerStride(), 1}, {w.data(), w.outerStride(), 1}, y.data(),
          y.outerStride(), accumulate);
}
/// y (=|+=) a^T b for row-major a [K, M], b [K, N].
template <class T, class A, class B, class Y>
void matmul_tn(const A& a, const B& b, Y& y, bool accumulate = false) {
  gemm<T>(a.cols(), b.cols(), a.rows(), {a.data(), 1, a.outerStride()}, {b.data(), b.outerStride(), 1}, y.data(),
          y.outerStride(), accumulate);
}

}  // namespace pprl::nn
