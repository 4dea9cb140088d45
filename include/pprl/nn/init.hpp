#pragma once
// Weight initialisations of the reference, all drawn from a seeded pprl::Rng: truncated normal (std 0.02,
// absolute bounds [-2, 2] as torch.nn.init.trunc_normal_'s defaults), PyTorch's default Linear (kaiming-uniform
// with a = sqrt(5), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias) and xavier-uniform.
#include <cmath>

#include "pprl/core/random.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// Which initialisation a Linear layer gets.
enum class Init {
  torch_default,   ///< nn.Linear default: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in))
  trunc_normal,    ///< trunc_normal_(std=0.02) on the weight (values outside [-2, 2] redrawn), bias 0
  xavier_uniform,  ///< U(-sqrt(6/(fan_in+fan_out)), +sqrt(...)) on the weight, bias 0
  zeros,           ///< everything 0
};

/// Fills m with U(lo, hi).
template <class T>
void fill_uniform(Mat<T>& m, Rng& rng, double lo, double hi) {
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<T>(rng.uniform(lo, hi));
}

/// Fills m with a normal(0, std) truncated to [a, b] (absolute bounds, as torch.nn.init.trunc_normal_'s
/// defaults a = -2, b = 2: with std 0.02 the cut is never reached in practice), by rejection.
template <class T>
void fill_trunc_normal(Mat<T>& m, Rng& rng, double stddev, double a = -2.0, double b = 2.0) {
  for (Eigen::Index i = 0; i < m.size(); ++i) {
    double v;
    do {
      v = rng.normal(0.0, stddev);
    } while (v < a || v > b);
    m.data()[i] = static_cast<T>(v);
  }
}

}  // namespace pprl::nn
