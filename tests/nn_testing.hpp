#pragma once
// Helpers for the nn tests: loading PyTorch fixtures into matrices, tolerance comparisons, and central
// finite-difference gradient checks in double precision.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/nn/tensor.hpp"
#include "sanitizer.hpp"

namespace pprl::test {

using nn::Mat;

/// Loads tests/data/nn/<name>.safetensors.
inline io::SafeTensors fixture(const std::string& name) {
  return io::SafeTensors::load(std::string(PPRL_TEST_DATA_DIR) + "/nn/" + name + ".safetensors");
}

/// A fixture tensor as a rows x cols matrix (the tensor's element count must match).
template <class T = float>
Mat<T> tensor(const io::SafeTensors& st, const std::string& name, Eigen::Index rows, Eigen::Index cols) {
  const auto v = st.get<T>(name);
  REQUIRE_MESSAGE(static_cast<Eigen::Index>(v.size()) == rows * cols, name);
  Mat<T> m(rows, cols);
  std::copy(v.begin(), v.end(), m.data());
  return m;
}
/// The tensor as one row.
template <class T = float>
Mat<T> row_tensor(const io::SafeTensors& st, const std::string& name) {
  const auto v = st.get<T>(name);
  Mat<T> m(1, static_cast<Eigen::Index>(v.size()));
  std::copy(v.begin(), v.end(), m.data());
  return m;
}

/// Largest |a - b| relative to the largest |b| (the tensor's scale): the error measure of the PyTorch checks.
template <class A, class B>
double rel_error(const A& a, const B& b) {
  REQUIRE(a.rows() == b.rows());
  REQUIRE(a.cols() == b.cols());
  const double scale = std::max(b.template cast<double>().cwiseAbs().maxCoeff(), 1e-30);
  return (a.template cast<double>() - b.template cast<double>()).cwiseAbs().maxCoeff() / scale;
}

#define PPRL_CHECK_CLOSE(a, b, tol)                   \
  do {                                                \
    const double pprl_err_ = ::pprl::test::rel_error((a), (b)); \
    INFO(#a " vs " #b ": relative error ", pprl_err_); \
    CHECK(pprl_err_ <= (tol));                        \
  } while (0)

/// Under AddressSanitizer (the sanitizer stage of scripts/test.sh) a finite-difference check looks at 2 entries
/// per parameter at most: the sanitizer is there to watch the forward and backward passes' memory, which a few
/// evaluations exercise as well as hundreds; the Release build checks every sampled entry's value.
#if defined(PPRL_TEST_ASAN)
inline constexpr Eigen::Index kFdSampleCap = 2;
#else
inline constexpr Eigen::Index kFdSampleCap = 0;
#endif

/// Compares an analytic gradient with central differences of loss() with respect to every entry of value
/// (or `samples` entries spread over it). Returns the largest error relative to max(|numeric|, |analytic|, 1e-2) (the floor absorbs the ~1e-9 round-off of
/// the difference quotient where a gradient is zero in exact arithmetic, such as the attention key bias).
inline double fd_error(Mat<double>& value, const Mat<double>& analytic, const std::function<double()>& loss,
                       Eigen::Index samples = 40, double h = 1e-6) {
  REQUIRE(value.size() == analytic.size());
  const Eigen::Index n = value.size();
  if (kFdSampleCap > 0) samples = std::min(samples, kFdSampleCap);
  const Eigen::Index step = std::max<Eigen::Index>(1, n / samples);
  double worst = 0.0;
  for (Eigen::Index i = 0; i < n; i += step) {
    const double old = value.data()[i];
    value.data()[i] = old + h;
    const double lp = loss();
    value.data()[i] = old - h;
    const double lm = loss();
    value.data()[i] = old;
    const double num = (lp - lm) / (2 * h);
    const double ana = analytic.data()[i];
    worst = std::max(worst, std::abs(num - ana) / std::max({std::abs(num), std::abs(ana), 1e-2}));
  }
  return worst;
}

}  // namespace pprl::test
