// The per-head attention kernels (attention_kernels.hpp: register-tiled small products, the transpose, the row
// softmax and its backward) against plain loops, and MultiheadAttention in float on its fast path against the
// same module in double on Eigen's path: forward, input gradient and every parameter gradient, with masks, with
// dropout, on token counts that cut the 6-row and 16-column tiles every way.
#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "nn_testing.hpp"
#include "pprl/nn.hpp"

using namespace pprl;
using namespace pprl::nn;

#if defined(__AVX512F__)  // the kernels are built for AVX-512 only (elsewhere the module runs on Eigen's path)

namespace {

std::vector<float> random_vec(std::size_t n, Rng& rng) {
  std::vector<float> v(n);
  for (float& x : v) x = static_cast<float>(rng.normal());
  return v;
}

}  // namespace

TEST_CASE("small_gemm matches the plain loop on every tile edge and operand layout") {
  Rng rng(1);
  const int sizes[] = {1, 2, 5, 6, 7, 13, 16, 17, 50, 63, 64, 65, 130};
  int cases = 0;
  for (int m : sizes)
    for (int n : sizes)
      for (int kk : {1, 4, 17, 64}) {
        // A by rows (the scores' Q) or by columns (P^T in dV), each with padding in its leading dimension
        for (bool a_by_columns : {false, true}) {
          const Eigen::Index lda = (a_by_columns ? m : kk) + 3, ldb = n + 5, ldc = n + 2;
          const std::vector<float> a = random_vec(static_cast<std::size_t>(lda * (a_by_columns ? kk : m)), rng);
          const std::vector<float> b = random_vec(static_cast<std::size_t>(ldb * kk), rng);
          const Eigen::Index ars = a_by_columns ? 1 : lda, acs = a_by_columns ? lda : 1;
          const float sentinel = 12345.0f;
          std::vector<float> c(static_cast<std::size_t>(ldc * m), sentinel), ref(c);
          nn::detail::small_gemm(m, n, kk, a.data(), ars, acs, b.data(), ldb, c.data(), ldc, 0.125f);
          nn::detail::small_gemm_reference<float>(m, n, kk, a.data(), ars, acs, b.data(), ldb, ref.data(), ldc, 0.125f);
          for (int i = 0; i < m; ++i)
            for (Eigen::Index j = 0; j < ldc; ++j) {
              const float got = c[static_cast<std::size_t>(i * ldc + j)], want = ref[static_cast<std::size_t>(i * ldc + j)];
              if (j >= n) {  // the padding between rows is not written
                REQUIRE(got == sentinel);
                continue;
              }
              // the bound: float round-off of a sum of kk products of unit normals
              INFO("m ", m, " n ", n, " k ", kk, " by columns ", a_by_columns, " at ", i, ", ", j);
              REQUIRE(std::abs(got - want) <= 1e-5f * (kk + std::abs(want)));
            }
          ++cases;
        }
      }
  CHECK(cases == 13 * 13 * 4 * 2);
}

TEST_CASE("transpose_block writes the columns as rows and zeros past the last row") {
  Rng rng(2);
  for (int rows : {1, 5, 16, 17, 50, 70})
    for (int cols : {1, 4, 16, 33, 64}) {
      const Eigen::Index ld = cols + 7, ldd = (rows + 15) / 16 * 16;
      const std::vector<float> src = random_vec(static_cast<std::size_t>(ld * rows), rng);
      std::vector<float> dst(static_cast<std::size_t>(ldd * cols), std::numeric_limits<float>::quiet_NaN());
      nn::detail::transpose_block(src.data(), ld, rows, cols, dst.data(), ldd);
      for (int c = 0; c < cols; ++c)
        for (Eigen::Index r = 0; r < ldd; ++r) {
          INFO("rows ", rows, " cols ", cols, " at ", c, ", ", r);
          REQUIRE(dst[static_cast<std::size_t>(c * ldd + r)] ==
                  (r < rows ? src[static_cast<std::size_t>(r * ld + c)] : 0.0f));
        }
    }
}

TEST_CASE("softmax_row and its backward match the definitions; masked entries give exact zeros") {
  Rng rng(3);
  const float ninf = -std::numeric_limits<float>::infinity();
  for (int n = 1; n <= 70; ++n) {
    INFO("n ", n);
    std::vector<float> x = random_vec(static_cast<std::size_t>(n), rng);
    for (float& v : x) v *= 4.0f;
    for (int j = 0; j < n; ++j)
      if (n > 1 && (j * 7 + n) % 5 == 0) x[static_cast<std::size_t>(j)] = ninf;  // masked keys
    std::vector<float> p = x;
    REQUIRE(nn::detail::softmax_row(p.data(), n));
    double mx = -1e300, sum = 0.0;
    for (float v : x) mx = std::max(mx, static_cast<double>(v));
    for (float v : x) sum += std::exp(static_cast<double>(v) - mx);
    double total = 0.0;
    for (int j = 0; j < n; ++j) {
      const float v = x[static_cast<std::size_t>(j)];
      if (v == ninf) {
        REQUIRE(p[static_cast<std::size_t>(j)] == 0.0f);
      } else {
        REQUIRE(std::abs(p[static_cast<std::size_t>(j)] - std::exp(v - mx) / sum) <= 1e-6);
      }
      total += p[static_cast<std::size_t>(j)];
    }
    CHECK(std::abs(total - 1.0) < 1e-5);

    // backward, with and without the dropout's kept mask
    const std::vector<float> g = random_vec(static_cast<std::size_t>(n), rng);
    for (bool with_dropout : {false, true}) {
      std::vector<float> dropped(p);
      for (int j = 0; j < n; j += 3) dropped[static_cast<std::size_t>(j)] = 0.0f;
      const float keep = 1.25f, scale = 0.3f;
      std::vector<float> dp = g;
      nn::detail::softmax_backward_row(dp.data(), p.data(), with_dropout ? dropped.data() : nullptr, keep, n, scale);
      std::vector<double> gd(g.begin(), g.end());
      if (with_dropout)
        for (int j = 0; j < n; ++j) gd[static_cast<std::size_t>(j)] = dropped[static_cast<std::size_t>(j)] != 0.0f ? gd[static_cast<std::size_t>(j)] * keep : 0.0;
      double dot = 0.0;
      for (int j = 0; j < n; ++j) dot += gd[static_cast<std::size_t>(j)] * p[static_cast<std::size_t>(j)];
      for (int j = 0; j < n; ++j) {
        const double want = scale * p[static_cast<std::size_t>(j)] * (gd[static_cast<std::size_t>(j)] - dot);
        REQUIRE(std::abs(dp[static_cast<std::size_t>(j)] - want) <= 1e-6 * (1.0 + std::abs(dot)));
      }
    }
  }
  // a row of -inf only: refused, and left as it was
  std::vector<float> all(20, ninf);
  CHECK_FALSE(nn::detail::softmax_row(all.data(), 20));
  for (float v : all) CHECK(v == ninf);
}

TEST_CASE("float attention takes the fast path in this build") {
  CHECK(MultiheadAttention<384, 6, float>::fast_heads);
  CHECK_FALSE(MultiheadAttention<384, 6, double>::fast_heads);
}

#endif  // __AVX512F__

namespace {

// float attention (its fast path where the build has one) against the double module with the same weights
template <int D, int H>
void check_against_double(Eigen::Index batch, Eigen::Index length, bool masked, double dropout, Rng& rng) {
  INFO("D ", D, " heads ", H, " batch ", batch, " length ", length, " masked ", masked, " dropout ", dropout);
  MultiheadAttention<D, H, double> m64(rng);
  MultiheadAttention<D, H, float> m32;
  std::vector<Mat<double>*> src;
  m64.for_each_param([&](const std::string&, Param<double>& p) {
    for (Eigen::Index i = 0; i < p.size(); ++i) p.value.data()[i] = 0.3 * rng.normal();
    src.push_back(&p.value);
  });
  std::size_t at = 0;
  m32.for_each_param([&](const std::string&, Param<float>& p) { p.value = src[at++]->template cast<float>(); });
  m64.dropout = m32.dropout = dropout;
  m64.rng.reseed(9);
  m32.rng.reseed(9);
  const Eigen::Index N = batch * length;
  Mat<double> x(N, D), dy(N, D);
  for (Eigen::Index i = 0; i < x.size(); ++i) x.data()[i] = rng.normal();
  for (Eigen::Index i = 0; i < dy.size(); ++i) dy.data()[i] = rng.normal();
  // key padding on the last keys of odd samples, and a causal mask (every query keeps key 0)
  std::vector<char> kp(static_cast<std::size_t>(N), 0), am(static_cast<std::size_t>(N * length), 0);
  for (Eigen::Index b = 0; b < batch; ++b) {
    if (b % 2 == 1)
      for (Eigen::Index t = length - length / 3; t < length; ++t) kp[static_cast<std::size_t>(b * length + t)] = t > 0;
    for (Eigen::Index i = 0; i < length; ++i)
      for (Eigen::Index j = i + 1; j < length; ++j) am[static_cast<std::size_t>((b * length + i) * length + j)] = 1;
  }
  AttentionMask mask;
  if (masked) mask = {reinterpret_cast<const bool*>(kp.data()), reinterpret_cast<const bool*>(am.data())};
  const Mat<float> x32 = x.cast<float>(), dy32 = dy.cast<float>();
  Mat<double> y64(N, D), dx64(N, D);
  Mat<float> y32(N, D), dx32(N, D);
  typename MultiheadAttention<D, H, double>::Cache c64;
  typename MultiheadAttention<D, H, float>::Cache c32;
  m64.forward(x, y64, batch, length, mask, Mode::train, &c64);
  m32.forward(x32, y32, batch, length, mask, Mode::train, &c32);
  PPRL_CHECK_CLOSE(y32, y64, 2e-5);
  Out<double> dxo64(dx64);
  Out<float> dxo32(dx32);
  m64.backward(x, dy, c64, &dxo64);
  m32.backward(x32, dy32, c32, &dxo32);
  PPRL_CHECK_CLOSE(dx32, dx64, 2e-5);
  std::vector<Mat<double>> grads;
  m64.for_each_param([&](const std::string&, Param<double>& p) { grads.push_back(p.grad); });
  at = 0;
  m32.for_each_param([&](const std::string& name, Param<float>& p) {
    INFO("gradient of ", name);
    PPRL_CHECK_CLOSE(p.grad, grads[at++], 2e-5);
  });
}

}  // namespace

TEST_CASE("float attention matches double attention on every tile edge, masked and with dropout") {
  Rng rng(4);
  for (Eigen::Index length : {1, 5, 6, 7, 16, 17, 50, 65}) {
    check_against_double<64, 4>(3, length, false, 0.0, rng);  // head dim 16: one vector
    check_against_double<96, 1>(2, length, length > 1, 0.0, rng);  // head dim 96: a tile and a half of columns
  }
  check_against_double<12, 3>(2, 5, true, 0.25, rng);  // head dim 4: masked lanes everywhere
  check_against_double<64, 4>(4, 50, true, 0.1, rng);
}

TEST_CASE("float attention refuses a query that may attend to no key") {
  MultiheadAttention<16, 2, float> mha;
  bool kp[3] = {true, true, true};
  Mat<float> x = Mat<float>::Ones(3, 16), y(3, 16);
  CHECK_THROWS_WITH_AS(mha.forward(x, y, 1, 3, AttentionMask{kp, nullptr}, Mode::eval),
                       doctest::Contains("query 0 of sample 0 may attend to no key"), InvalidArgument);
}
