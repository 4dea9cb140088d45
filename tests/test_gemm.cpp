// The blocked GEMM (AVX-512 micro-kernel for float, Eigen otherwise) against a plain triple loop, over edge
// shapes (partial micro-tiles, partial cache blocks), all operand layouts, and overwrite/accumulate.
#include <doctest/doctest.h>

#include "pprl/core/random.hpp"
#include "pprl/nn/gemm.hpp"

using namespace pprl;
using namespace pprl::nn;

TEST_CASE_TEMPLATE("gemm matches the triple loop on edge shapes and every layout", T, float, double) {
  Rng rng(1);
  const Eigen::Index Ms[] = {1, 13, 14, 15, 170, 337};
  const Eigen::Index Ns[] = {1, 31, 32, 33, 97};
  const Eigen::Index Ks[] = {1, 255, 256, 257, 600};
  for (Eigen::Index M : Ms)
    for (Eigen::Index N : Ns)
      for (Eigen::Index K : Ks) {
        if (M * N * K > 6000000) continue;
        Mat<T> a(M, K), at(K, M), b(K, N), bt(N, K);
        for (Eigen::Index i = 0; i < a.size(); ++i) a.data()[i] = static_cast<T>(rng.normal());
        for (Eigen::Index i = 0; i < b.size(); ++i) b.data()[i] = static_cast<T>(rng.normal());
        at = a.transpose();
        bt = b.transpose();
        Mat<T> ref(M, N);
        for (Eigen::Index i = 0; i < ref.size(); ++i) ref.data()[i] = static_cast<T>(rng.normal());
        Mat<T> start = ref;
        gemm_reference<T>(M, N, K, {a.data(), K, 1}, {b.data(), N, 1}, ref.data(), N, true);
        const double tol = (std::is_same_v<T, float> ? 2e-6 : 1e-13) * std::sqrt(static_cast<double>(K)) * 4;
        CAPTURE(M);
        CAPTURE(N);
        CAPTURE(K);
        for (int layout = 0; layout < 4; ++layout) {
          CAPTURE(layout);
          Mat<T> c = start;
          const Operand<T> A = layout & 1 ? Operand<T>{at.data(), 1, M} : Operand<T>{a.data(), K, 1};
          const Operand<T> B = layout & 2 ? Operand<T>{bt.data(), 1, K} : Operand<T>{b.data(), N, 1};
          gemm<T>(M, N, K, A, B, c.data(), N, true);
          REQUIRE((c - ref).cwiseAbs().maxCoeff() <= tol * (1 + ref.cwiseAbs().maxCoeff()));
          Mat<T> c2 = Mat<T>::Constant(M, N, T(7));
          gemm<T>(M, N, K, A, B, c2.data(), N, false);  // overwrite: the 7s must be gone
          REQUIRE((c2 - (ref - start)).cwiseAbs().maxCoeff() <= tol * (1 + ref.cwiseAbs().maxCoeff()));
        }
      }
}

TEST_CASE("matmul helpers: x W^T, x W, a^T b on row-major matrices with an output row stride") {
  Rng rng(2);
  Mat<float> x(20, 7), w(5, 7), w2(7, 5), a(7, 20);
  for (auto* m : {&x, &w, &w2, &a})
    for (Eigen::Index i = 0; i < m->size(); ++i) m->data()[i] = static_cast<float>(rng.normal());
  Mat<float> big = Mat<float>::Zero(20, 9);
  auto y = big.leftCols(5);
  matmul_nt<float>(x, w, y);
  CHECK((big.leftCols(5) - x * w.transpose()).cwiseAbs().maxCoeff() < 1e-5f);
  CHECK(big.rightCols(4).cwiseAbs().maxCoeff() == 0.0f);
  Mat<float> y2(20, 5);
  matmul_nn<float>(x, w2, y2);
  CHECK((y2 - x * w2).cwiseAbs().maxCoeff() < 1e-5f);
  Mat<float> y3 = Mat<float>::Ones(20, 20);
  matmul_tn<float>(a, a, y3, true);
  CHECK((y3 - (Mat<float>::Ones(20, 20) + a.transpose() * a)).cwiseAbs().maxCoeff() < 1e-4f);
}
