#pragma once
// The oneDNN backend of pprl::nn::gemm (compiled in with PPRL_HAVE_ONEDNN, which the CMake option
// PPRL_WITH_ONEDNN sets together with the link to DNNL::dnnl; chosen at run time with set_gemm_backend or
// PPRL_GEMM_BACKEND=onednn). Included by pprl/nn/gemm.hpp; not meant to be included alone.
//
// - fp32: dnnl_sgemm (row-major BLAS semantics, each operand plain or transposed).
// - bf16: the float operands are rounded to bfloat16 (round to nearest even, as the built-in kernel does) into
//   per-thread buffers, and oneDNN's matmul primitive multiplies them into float C (a sum post-op when
//   accumulating). Its brgemm implementation uses AMX tiles where the CPU has them and Linux granted the
//   permission (requested once through pprl::cpu::request_amx; without it oneDNN falls back to AVX512-BF16 or
//   its reference code). Primitives are created once per shape and kept per thread. Where oneDNN has no bf16
//   matmul for the CPU (oneDNN 2.6 needs AVX-512 for one: on an AVX2-only CPU it reports "unimplemented"), the
//   operands are rounded to bfloat16 into float buffers and multiplied by dnnl_sgemm: the same rounding of the
//   operands and float accumulation, without the speed-up.
//
// Operands with neither stride 1 (not a plain or transposed matrix) are left to the built-in code (the function
// returns false).
#include <oneapi/dnnl/dnnl.hpp>

#include <map>
#include <set>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#include "pprl/core/cpu.hpp"

namespace pprl::nn::detail {

inline std::runtime_error onednn_error(const char* what, dnnl_status_t status) {
  return std::runtime_error(std::string("pprl::nn gemm (oneDNN): ") + what + " failed with status " +
                            std::to_string(static_cast<int>(status)));
}

// The layout of a float operand as a BLAS transposition flag and leading dimension; false if neither stride is 1.
inline bool blas_layout(Eigen::Index rows, Eigen::Index cols, Eigen::Index row_stride, Eigen::Index col_stride,
                        char& trans, Eigen::Index& ld) {
  if (col_stride == 1 && (row_stride >= std::max<Eigen::Index>(cols, 1) || rows == 1)) {
    trans = 'N';
    ld = std::max<Eigen::Index>(row_stride, std::max<Eigen::Index>(cols, 1));
    return true;
  }
  if (row_stride == 1 && (col_stride >= std::max<Eigen::Index>(rows, 1) || cols == 1)) {
    trans = 'T';
    ld = std::max<Eigen::Index>(col_stride, std::max<Eigen::Index>(rows, 1));
    return true;
  }
  return false;
}

// Rounds a rows x cols float operand into a dense bf16 matrix of the same orientation ('N': row-major,
// 'T': column-major).
inline void to_bf16_dense(const float* src, Eigen::Index rows, Eigen::Index cols, char trans, Eigen::Index ld,
                          std::uint16_t* dst) {
  const Eigen::Index runs = trans == 'N' ? rows : cols, len = trans == 'N' ? cols : rows;
  for (Eigen::Index r = 0; r < runs; ++r) {
    const float* s = src + r * ld;
    std::uint16_t* d = dst + r * len;
    Eigen::Index i = 0;
#if defined(__AVX512BF16__)
    for (; i + 16 <= len; i += 16)
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(d + i),
                          reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(_mm512_loadu_ps(s + i))));
#endif
    for (; i < len; ++i) d[i] = to_bf16_bits(s[i]);
  }
}

struct OnednnBf16 {
  using Key = std::tuple<Eigen::Index, Eigen::Index, Eigen::Index, char, char, Eigen::Index, bool>;
  dnnl::engine engine{dnnl::engine::kind::cpu, 0};
  dnnl::stream stream{engine};
  std::map<Key, dnnl::matmul> primitives;
  std::vector<std::uint16_t> a, b;
  std::set<Key> no_bf16_matmul;  // shapes oneDNN has no bf16 matmul for (on this CPU): round, then dnnl_sgemm
  std::vector<float> af, bf;
};

// Rounds a rows x cols float operand to bfloat16 precision into a dense float matrix of the same orientation.
inline void round_bf16_dense(const float* src, Eigen::Index rows, Eigen::Index cols, char trans, Eigen::Index ld,
                             float* dst) {
  const Eigen::Index runs = trans == 'N' ? rows : cols, len = trans == 'N' ? cols : rows;
  for (Eigen::Index r = 0; r < runs; ++r)
    for (Eigen::Index i = 0; i < len; ++i) dst[r * len + i] = round_to_bf16(src[r * ld + i]);
}

inline OnednnBf16& onednn_bf16_state() {
  thread_local OnednnBf16 state;
  return state;
}

// dnnl_sgemm for C (+)= A B. Without AVX-512, oneDNN 2.6's sgemm splits the reduction among its threads by
// their number (the bits change with the thread count), so there each call runs on one thread, as a product
// inside a parallel region does anyway, and pprl cuts the product itself (onednn_sgemm_parts); with AVX-512 it
// cuts only rows and columns and keeps its threads.
inline dnnl_status_t onednn_sgemm(char ta, char tb, Eigen::Index M, Eigen::Index N, Eigen::Index K, const float* A,
                                  Eigen::Index lda, const float* B, Eigen::Index ldb, float beta, float* C,
                                  Eigen::Index ldc) {
#if !defined(__AVX512F__) && defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  const int saved = omp_get_max_threads();
  if (saved != 1) omp_set_num_threads(1);
  const dnnl_status_t st = dnnl_sgemm(ta, tb, M, N, K, 1.0f, A, lda, B, ldb, beta, C, ldc);
  if (saved != 1) omp_set_num_threads(saved);
  return st;
#else
  return dnnl_sgemm(ta, tb, M, N, K, 1.0f, A, lda, B, ldb, beta, C, ldc);
#endif
}

// Without AVX-512: how many bands of C (for_gemm_bands) a product is cut into for oneDNN's single-threaded
// sgemm. How oneDNN's kernels block a product is not pprl's to know, so the count depends on the shape only,
// never on the thread count (the bands are dealt to however many threads there are, and the bits stay the
// same): 1 below 2e6 multiply-adds, else the largest power of two (an even share for 2, 4, 8 or 16 threads) up
// to 16 that leaves bands of at least 64 rows (or columns).
inline int onednn_sgemm_parts(Eigen::Index M, Eigen::Index N, Eigen::Index K) {
  if (static_cast<double>(M) * N * K < 2.0e6) return 1;
  const Eigen::Index most = std::max(M, N) / 64;
  int parts = 1;
  while (parts < 16 && 2 * parts <= most) parts *= 2;
  return parts;
}

template <class T>
bool onednn_gemm(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C, Eigen::Index ldc,
                 bool accumulate, bool bf16) {
  if constexpr (!std::is_same_v<T, float>) {
    return false;
  } else {
    char ta = 0, tb = 0;
    Eigen::Index lda = 0, ldb = 0;
    if (K == 0 || !blas_layout(M, K, A.row_stride, A.col_stride, ta, lda) ||
        !blas_layout(K, N, B.row_stride, B.col_stride, tb, ldb))
      return false;
    // C (+)= a b through dnnl_sgemm, a and b laid out as ta, tb with leading dimensions la, lb
    auto sgemm = [&](const float* a, Eigen::Index la, const float* b, Eigen::Index lb, const char* what) {
      auto band = [&](Eigen::Index i0, Eigen::Index i1, Eigen::Index j0, Eigen::Index j1) {
        const dnnl_status_t st = onednn_sgemm(ta, tb, i1 - i0, j1 - j0, K, a + (ta == 'N' ? i0 * la : i0), la,
                                              b + (tb == 'N' ? j0 : j0 * lb), lb, accumulate ? 1.0f : 0.0f,
                                              C + i0 * ldc + j0, ldc);
        if (st != dnnl_success) throw onednn_error(what, st);
      };
#if defined(__AVX512F__)
      band(0, M, 0, N);  // oneDNN cuts the product among its threads itself (rows and columns only)
#else
      for_gemm_bands(M, N, 16, 16, 64, onednn_sgemm_parts(M, N, K), gemm_team(M, N, K), band, [] {});
#endif
    };
    if (!bf16) {
      sgemm(A.data, lda, B.data, ldb, "dnnl_sgemm");
      return true;
    }
    (void)cpu::request_amx();
    OnednnBf16& s = onednn_bf16_state();
    auto rounded_sgemm = [&] {
      s.af.resize(static_cast<std::size_t>(M * K));
      s.bf.resize(static_cast<std::size_t>(K * N));
      round_bf16_dense(A.data, M, K, ta, lda, s.af.data());
      round_bf16_dense(B.data, K, N, tb, ldb, s.bf.data());
      sgemm(s.af.data(), ta == 'N' ? K : M, s.bf.data(), tb == 'N' ? N : K, "dnnl_sgemm (bf16-rounded operands)");
      return true;
    };
    const OnednnBf16::Key key{M, N, K, ta, tb, ldc, accumulate};
    if (s.no_bf16_matmul.count(key)) return rounded_sgemm();
    s.a.resize(static_cast<std::size_t>(M * K));
    s.b.resize(static_cast<std::size_t>(K * N));
    to_bf16_dense(A.data, M, K, ta, lda, s.a.data());
    to_bf16_dense(B.data, K, N, tb, ldb, s.b.data());
    using dnnl::memory;
    auto strides = [](char t, Eigen::Index rows, Eigen::Index cols) {
      return t == 'N' ? memory::dims{cols, 1} : memory::dims{1, rows};
    };
    const memory::desc a_md({M, K}, memory::data_type::bf16, strides(ta, M, K));
    const memory::desc b_md({K, N}, memory::data_type::bf16, strides(tb, K, N));
    const memory::desc c_md({M, N}, memory::data_type::f32, memory::dims{ldc, 1});
    auto it = s.primitives.find(key);
    if (it == s.primitives.end()) {
      try {
        dnnl::primitive_attr attr;
        if (accumulate) {
          dnnl::post_ops ops;
          ops.append_sum(1.0f);
          attr.set_post_ops(ops);
        }
        const dnnl::matmul::primitive_desc pd(dnnl::matmul::desc(a_md, b_md, c_md), attr, s.engine);
        it = s.primitives.emplace(key, dnnl::matmul(pd)).first;
      } catch (const dnnl::error& e) {
        if (e.status != dnnl_unimplemented) throw onednn_error("creating the bf16 matmul primitive", e.status);
        s.no_bf16_matmul.insert(key);
        return rounded_sgemm();
      }
    }
    memory am(a_md, s.engine, s.a.data()), bm(b_md, s.engine, s.b.data()), cm(c_md, s.engine, C);
    it->second.execute(s.stream, {{DNNL_ARG_SRC, am}, {DNNL_ARG_WEIGHTS, bm}, {DNNL_ARG_DST, cm}});
    s.stream.wait();
    return true;
  }
}

}  // namespace pprl::nn::detail
