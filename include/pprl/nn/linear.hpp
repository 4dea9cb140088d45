#pragma once
// Linear layer y = x W^T + b with W stored [Out, In] as in PyTorch.
#include <cmath>
#include <string>

#include "pprl/nn/gemm.hpp"
#include "pprl/nn/init.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// Fully connected layer from In to Out features; Bias selects the optional bias.
template <int In_, int Out_, class T = float, bool Bias = true>
struct Linear {
  static_assert(In_ > 0 && Out_ > 0, "Linear: widths must be positive");
  static constexpr int in_features = In_;
  static constexpr int out_features = Out_;
  static constexpr bool has_bias = Bias;
  using scalar_type = T;

  Param<T> weight = Param<T>::matrix(Out_, In_);
  Param<T> bias = Param<T>::vector(Bias ? Out_ : 0);

  Linear() = default;
  Linear(Rng& rng, Init init = Init::torch_default) { reset(rng, init); }

  /// Re-initialises the parameters.
  void reset(Rng& rng, Init init = Init::torch_default) {
    const double fan_in = In_, fan_out = Out_;
    switch (init) {
      case Init::torch_default: {
        const double bound = 1.0 / std::sqrt(fan_in);
        fill_uniform(weight.value, rng, -bound, bound);
        if constexpr (Bias) fill_uniform(bias.value, rng, -bound, bound);
        break;
      }
      case Init::trunc_normal:
        fill_trunc_normal(weight.value, rng, 0.02);
        bias.value.setZero();
        break;
      case Init::xavier_uniform: {
        const double bound = std::sqrt(6.0 / (fan_in + fan_out));
        fill_uniform(weight.value, rng, -bound, bound);
        bias.value.setZero();
        break;
      }
      case Init::zeros:
        weight.value.setZero();
        bias.value.setZero();
        break;
    }
  }

  /// y = x W^T + b; x is [rows, In], y is [rows, Out].
  void forward(In<T> x, Out<T> y) const {
    check_cols(x, In_, "Linear::forward input");
    check_shape(y, x.rows(), Out_, "Linear::forward output");
    // the bias added in the product's last store; the weight through its inference pack in an nn::Frozen
    matmul_nt<T>(x, weight, y, Bias ? bias.value.data() : nullptr);
  }

  /// Accumulates dW += dy^T x and db += sum_rows(dy) (unless param_grads is false: the input gradient only, for
  /// a frozen layer); writes dx = dy W when dx is given.
  void backward(In<T> x, In<T> dy, Out<T>* dx = nullptr, bool param_grads = true) {
    check_shape(dy, x.rows(), Out_, "Linear::backward output gradient");
    if (param_grads) {
      matmul_tn<T>(dy, x, weight.grad, /*accumulate=*/true);
      if constexpr (Bias) add_column_sums<T>(dy, bias.grad.row(0), reduce_);
    }
    if (dx) {
      check_shape(*dx, x.rows(), In_, "Linear::backward input gradient");
      matmul_nn<T>(dy, weight.value, *dx);
    }
  }

  /// Visits (name, parameter) pairs with PyTorch's names under the prefix.
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "weight", weight);
    if constexpr (Bias) f(prefix + "bias", bias);
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}

  /// Multiply-accumulates per row (for GFLOP/s figures).
  static constexpr double macs_per_row() { return double(In_) * Out_; }

 private:
  ReduceScratch reduce_;  // the bias gradient's column sums
};

}  // namespace pprl::nn
