#pragma once
// LayerNorm over the features of each row, and BatchNorm over the rows (PyTorch's BatchNorm1d on [rows, C]).
#include <cmath>
#include <string>

#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// LayerNorm(D, eps) with affine weight and bias: y = (x - mean) / sqrt(var + eps) * w + b, per row.
template <int D, class T = float>
struct LayerNorm {
  static constexpr int features = D;
  using scalar_type = T;
  Param<T> weight = Param<T>::vector(D);
  Param<T> bias = Param<T>::vector(D);
  T eps = T(1e-5);

  /// What backward needs besides the input: the per-row mean and 1/std.
  struct Cache {
    Workspace<T> stats;
    Eigen::Index rows = 0;
  };

  LayerNorm() { weight.value.setOnes(); }

  /// y = LN(x); keeps the statistics in cache when given.
  void forward(In<T> x, Out<T> y, Cache* cache = nullptr) const {
    check_cols(x, D, "LayerNorm::forward input");
    check_shape(y, x.rows(), D, "LayerNorm::forward output");
    T* stats = cache ? cache->stats.data(static_cast<std::size_t>(2 * x.rows())) : nullptr;
    if (cache) cache->rows = x.rows();
    const auto w = weight.value.row(0);
    const auto b = bias.value.row(0);
    for_row_chunks(x.rows(), D, [&](Eigen::Index r0, Eigen::Index r1) {
      for (Eigen::Index r = r0; r < r1; ++r) {
        const auto xr = x.row(r);
        const T mean = xr.mean();
        const T var = (xr.array() - mean).square().mean();
        const T rstd = T(1) / std::sqrt(var + eps);
        y.row(r) = ((xr.array() - mean) * rstd * w.array() + b.array()).matrix();
        if (stats) {
          stats[2 * r] = mean;
          stats[2 * r + 1] = rstd;
        }
      }
    });
  }

  /// Accumulates dw, db; writes dx when given. x is the forward input. The rows' dx and the weight and bias
  /// gradients' column sums (in double, by blocks of rows: reduce_row_blocks) are cut among the threads.
  void backward(In<T> x, In<T> dy, const Cache& cache, Out<T>* dx = nullptr) {
    check_shape(dy, cache.rows, D, "LayerNorm::backward output gradient");
    check_shape(x, cache.rows, D, "LayerNorm::backward input");
    if (dx) check_shape(*dx, cache.rows, D, "LayerNorm::backward input gradient");
    const T* stats = cache.stats.data();
    const auto w = weight.value.row(0).array();
    double* sums = reduce_.sums.data(2 * D);
    reduce_row_blocks<double>(cache.rows, 2 * D, reduce_.partials, sums,
                              [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
      Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> gw(acc, D), gb(acc + D, D);
      for (Eigen::Index r = r0; r < r1; ++r) {
        const T mean = stats[2 * r], rstd = stats[2 * r + 1];
        const auto xhat = (x.row(r).array() - mean) * rstd;
        const auto dyr = dy.row(r).array();
        gw += (dyr * xhat).template cast<double>();
        gb += dyr.template cast<double>();
        if (dx) {
          const T m1 = (dyr * w).mean();
          const T m2 = (dyr * w * xhat).mean();
          dx->row(r) = (rstd * (dyr * w - m1 - xhat * m2)).matrix();
        }
      }
    });
    for (Eigen::Index c = 0; c < D; ++c) {
      weight.grad(0, c) += static_cast<T>(sums[c]);
      bias.grad(0, c) += static_cast<T>(sums[D + c]);
    }
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "weight", weight);
    f(prefix + "bias", bias);
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}

 private:
  ReduceScratch reduce_;  // the weight and bias gradients' column sums
};

/// BatchNorm over rows for C channels (PyTorch BatchNorm1d on [rows, C]): in training, batch statistics
/// (biased variance for normalising) and running statistics updated with momentum (unbiased variance, as
/// PyTorch); in evaluation, the running statistics.
template <int C, class T = float>
struct BatchNorm {
  static constexpr int features = C;
  using scalar_type = T;
  Param<T> weight = Param<T>::vector(C);
  Param<T> bias = Param<T>::vector(C);
  Buffer<T> running_mean = Buffer<T>::vector(C, T(0));
  Buffer<T> running_var = Buffer<T>::vector(C, T(1));
  std::int64_t num_batches_tracked = 0;
  T eps = T(1e-5);
  T momentum = T(0.1);

  /// Per-channel mean and 1/std used in the forward, and the mode.
  struct Cache {
    Mat<T> mean = Mat<T>::Zero(1, C);
    Mat<T> rstd = Mat<T>::Zero(1, C);
    Mode mode = Mode::train;
    Eigen::Index rows = 0;
  };

  BatchNorm() { weight.value.setOnes(); }

  /// y = BN(x). In training mode the running statistics are updated (x needs 2 or more rows). The column sums
  /// (in double, by blocks of rows: reduce_row_blocks) and the normalisation are cut among the threads.
  void forward(In<T> x, Out<T> y, Mode mode, Cache* cache = nullptr) {
    check_cols(x, C, "BatchNorm::forward input");
    check_shape(y, x.rows(), C, "BatchNorm::forward output");
    const Eigen::Index n = x.rows();
    auto& mean = mean_;
    auto& rstd = rstd_;
    if (mode == Mode::train) {
      require(n > 1, "BatchNorm::forward: training needs more than one row per channel, got ", n);
      const double* col_sums = column_sums<T>(x, reduce_);
      for (Eigen::Index c = 0; c < C; ++c) mean(c) = static_cast<T>(col_sums[c] / static_cast<double>(n));
      double* sums = reduce_.sums.data(C);
      reduce_row_blocks<double>(n, C, reduce_.partials, sums, [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
        Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> a(acc, C);
        for (Eigen::Index r = r0; r < r1; ++r) a += (x.row(r).array() - mean).template cast<double>().square();
      });
      auto& var = var_;
      for (Eigen::Index c = 0; c < C; ++c) var(c) = static_cast<T>(sums[c] / static_cast<double>(n));
      rstd = (var + eps).rsqrt();
      const T unbias = static_cast<T>(n) / static_cast<T>(n - 1);
      running_mean.value.row(0).array() = (T(1) - momentum) * running_mean.value.row(0).array() + momentum * mean;
      running_var.value.row(0).array() =
          (T(1) - momentum) * running_var.value.row(0).array() + momentum * var * unbias;
      ++num_batches_tracked;
    } else {
      mean = running_mean.value.row(0).array();
      rstd = (running_var.value.row(0).array() + eps).rsqrt();
    }
    auto& scale = scale_;
    auto& shift = shift_;
    scale = rstd * weight.value.row(0).array();
    shift = bias.value.row(0).array() - mean * scale;
    for_row_chunks(n, C, [&](Eigen::Index r0, Eigen::Index r1) {
      for (Eigen::Index r = r0; r < r1; ++r) y.row(r) = (x.row(r).array() * scale + shift).matrix();
    });
    if (cache) {
      cache->mean.row(0) = mean.matrix();
      cache->rstd.row(0) = rstd.matrix();
      cache->mode = mode;
      cache->rows = n;
    }
  }

  /// Accumulates dw, db; writes dx when given. x is the forward input.
  void backward(In<T> x, In<T> dy, const Cache& cache, Out<T>* dx = nullptr) {
    check_shape(dy, cache.rows, C, "BatchNorm::backward output gradient");
    check_shape(x, cache.rows, C, "BatchNorm::backward input");
    if (dx) check_shape(*dx, cache.rows, C, "BatchNorm::backward input gradient");
    const Eigen::Index n = cache.rows;
    const auto mean = cache.mean.row(0).array();
    const auto rstd = cache.rstd.row(0).array();
    auto& sum_dy = mean_;
    auto& sum_dy_xhat = rstd_;
    double* sums = reduce_.sums.data(2 * C);
    reduce_row_blocks<double>(n, 2 * C, reduce_.partials, sums, [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
      Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> a(acc, C), a2(acc + C, C);
      for (Eigen::Index r = r0; r < r1; ++r) {
        const auto dyr = dy.row(r).array();
        a += dyr.template cast<double>();
        a2 += (dyr * (x.row(r).array() - mean) * rstd).template cast<double>();
      }
    });
    for (Eigen::Index c = 0; c < C; ++c) {
      sum_dy(c) = static_cast<T>(sums[c]);
      sum_dy_xhat(c) = static_cast<T>(sums[C + c]);
    }
    weight.grad.row(0).array() += sum_dy_xhat;
    bias.grad.row(0).array() += sum_dy;
    if (!dx) return;
    auto& wr = scale_;
    wr = weight.value.row(0).array() * rstd;
    if (cache.mode == Mode::eval) {
      for_row_chunks(n, C, [&](Eigen::Index r0, Eigen::Index r1) {
        for (Eigen::Index r = r0; r < r1; ++r) dx->row(r) = (dy.row(r).array() * wr).matrix();
      });
      return;
    }
    // dx = w rstd (dy - mean(dy) - xhat mean(dy xhat))
    auto& m1 = shift_;
    auto& m2 = var_;
    m1 = sum_dy / static_cast<T>(n);
    m2 = sum_dy_xhat / static_cast<T>(n);
    for_row_chunks(n, C, [&](Eigen::Index r0, Eigen::Index r1) {
      for (Eigen::Index r = r0; r < r1; ++r) {
        const auto xhat = (x.row(r).array() - mean) * rstd;
        dx->row(r) = (wr * (dy.row(r).array() - m1 - xhat * m2)).matrix();
      }
    });
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "weight", weight);
    f(prefix + "bias", bias);
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    f(prefix + "running_mean", running_mean);
    f(prefix + "running_var", running_var);
  }

 private:
  using RowArray = Eigen::Array<T, 1, Eigen::Dynamic>;
  RowArray mean_ = RowArray::Zero(C), rstd_ = RowArray::Zero(C), var_ = RowArray::Zero(C), scale_ = RowArray::Zero(C),
           shift_ = RowArray::Zero(C);
  ReduceScratch reduce_;  // the column sums (statistics in forward, gradients in backward)
};

}  // namespace pprl::nn
