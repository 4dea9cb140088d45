#pragma once
// LayerNorm over the features of each row, and BatchNorm over the rows (PyTorch's BatchNorm1d on [rows, C]).
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <string>

#include "pprl/core/collective.hpp"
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

/// Per-channel statistics of a part of a batch (a shard), for a BatchNorm whose batch is cut into parts that run
/// apart (a sharded SAC update): the row count, the mean and the sum of squared deviations from it, in double.
/// combine() merges the parts in the order given (the pairwise update of Chan, Golub and LeVeque), so that the
/// result depends on how the batch is cut but not on which thread computed which part.
struct ChannelMoments {
  Eigen::Index n = 0;
  Eigen::ArrayXd mean, m2;
  /// The moments of parts[0], ..., parts[k - 1] taken together.
  static void combine(const ChannelMoments* parts, std::size_t k, ChannelMoments& out) {
    require(k > 0, "ChannelMoments::combine: no parts");
    out.n = parts[0].n;
    out.mean = parts[0].mean;
    out.m2 = parts[0].m2;
    for (std::size_t i = 1; i < k; ++i) {
      const ChannelMoments& p = parts[i];
      require(p.mean.size() == out.mean.size(), "ChannelMoments::combine: parts of different widths");
      if (p.n == 0) continue;
      const double na = static_cast<double>(out.n), nb = static_cast<double>(p.n), n = na + nb;
      for (Eigen::Index c = 0; c < out.mean.size(); ++c) {
        const double delta = p.mean[c] - out.mean[c];
        out.mean[c] += delta * nb / n;
        out.m2[c] += p.m2[c] + delta * delta * na * nb / n;
      }
      out.n += p.n;
    }
  }
  /// The moments over every rank of `world` (each rank's in, the whole's out, the same bits on every rank):
  /// two sums, of n * mean (and n), then of m2 + n (mean - the whole's mean)^2.
  void allreduce(Collective& world) {
    const Eigen::Index C = mean.size();
    buf_.resize(C + 1);
    buf_[0] = static_cast<double>(n);
    buf_.tail(C) = mean * static_cast<double>(n);
    world.allreduce_sum({buf_.data(), static_cast<std::size_t>(C + 1)});
    const double total = buf_[0];
    if (total <= 0) {
      n = 0;
      return;
    }
    const Eigen::ArrayXd whole = buf_.tail(C) / total;
    buf_.head(C) = m2 + static_cast<double>(n) * (mean - whole).square();
    world.allreduce_sum({buf_.data(), static_cast<std::size_t>(C)});
    m2 = buf_.head(C).max(0.0);
    mean = whole;
    n = static_cast<Eigen::Index>(total);
  }

 private:
  Eigen::ArrayXd buf_;
};
/// Per-channel gradient sums of a part of a batch for BatchNorm's backward: sum dy and sum dy * xhat (double);
/// combine() adds the parts in the order given.
struct ChannelGradSums {
  Eigen::Index n = 0;
  Eigen::ArrayXd dy, dy_xhat;
  static void combine(const ChannelGradSums* parts, std::size_t k, ChannelGradSums& out) {
    require(k > 0, "ChannelGradSums::combine: no parts");
    out.n = parts[0].n;
    out.dy = parts[0].dy;
    out.dy_xhat = parts[0].dy_xhat;
    for (std::size_t i = 1; i < k; ++i) {
      require(parts[i].dy.size() == out.dy.size(), "ChannelGradSums::combine: parts of different widths");
      out.n += parts[i].n;
      out.dy += parts[i].dy;
      out.dy_xhat += parts[i].dy_xhat;
    }
  }
  /// The sums over every rank of `world`, the same bits on every rank.
  void allreduce(Collective& world) {
    const Eigen::Index C = dy.size();
    buf_.resize(2 * C + 1);
    buf_[0] = static_cast<double>(n);
    buf_.segment(1, C) = dy;
    buf_.tail(C) = dy_xhat;
    world.allreduce_sum({buf_.data(), static_cast<std::size_t>(2 * C + 1)});
    n = static_cast<Eigen::Index>(buf_[0]);
    dy = buf_.segment(1, C);
    dy_xhat = buf_.tail(C);
  }

 private:
  Eigen::ArrayXd buf_;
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
  /// Synchronised BatchNorm: with a collective, training-mode forward() and backward() take the statistics and
  /// the gradient sums over the rows of every rank (PyTorch's SyncBatchNorm); every rank must then call them
  /// together. Null (the default): this process's rows alone.
  Collective* sync = nullptr;

  /// Per-channel mean and 1/std used in the forward, and the mode.
  struct Cache {
    Mat<T> mean = Mat<T>::Zero(1, C);
    Mat<T> rstd = Mat<T>::Zero(1, C);
    Mode mode = Mode::train;
    Eigen::Index rows = 0;
    Eigen::Index batch_rows = 0;  ///< > 0: a synchronised forward over this many rows of every rank
  };

  BatchNorm() { weight.value.setOnes(); }

  /// y = BN(x). In training mode the running statistics are updated (x needs 2 or more rows). The column sums
  /// (in double, by blocks of rows: reduce_row_blocks) and the normalisation are cut among the threads.
  void forward(In<T> x, Out<T> y, Mode mode, Cache* cache = nullptr) {
    check_cols(x, C, "BatchNorm::forward input");
    check_shape(y, x.rows(), C, "BatchNorm::forward output");
    const Eigen::Index n = x.rows();
    if (mode == Mode::train && sync) {
      moments(x, sync_moments_);
      sync_moments_.allreduce(*sync);
      forward_with(x, y, sync_moments_, cache);
      if (cache) cache->batch_rows = sync_moments_.n;
      track(sync_moments_);
      return;
    }
    if (mode == Mode::train) {
      require(n > 1, "BatchNorm::forward: training needs more than one row per channel, got ", n);
      const double* sq = moments_of(x, nullptr);
      for (Eigen::Index c = 0; c < C; ++c) var_(c) = static_cast<T>(sq[c] / static_cast<double>(n));
      track_stats(n);
    } else {
      mean_ = running_mean.value.row(0).array();
      var_ = running_var.value.row(0).array();
    }
    normalise(x, y, mode, cache);
  }

  /// The batch cut into parts that run apart (one BatchNorm per part, the same parameters): moments() gives a
  /// part's statistics, ChannelMoments::combine the batch's, forward_with() normalises a part with them in
  /// training mode (as forward() would the whole batch, up to the order of the sums), and track() moves the
  /// running statistics once, on the module that keeps them.
  void moments(In<T> x, ChannelMoments& out) {
    check_cols(x, C, "BatchNorm::moments input");
    out.n = x.rows();
    out.mean.resize(C);
    out.m2.resize(C);
    if (out.n == 0) {
      out.mean.setZero();
      out.m2.setZero();
      return;
    }
    moments_of(x, &out);
  }
  void forward_with(In<T> x, Out<T> y, const ChannelMoments& batch, Cache* cache = nullptr) {
    check_cols(x, C, "BatchNorm::forward_with input");
    check_shape(y, x.rows(), C, "BatchNorm::forward_with output");
    set_batch_stats(batch, "BatchNorm::forward_with");
    normalise(x, y, Mode::train, cache);
  }
  void track(const ChannelMoments& batch) {
    set_batch_stats(batch, "BatchNorm::track");
    track_stats(batch.n);
  }

  /// Accumulates dw, db; writes dx when given. x is the forward input.
  void backward(In<T> x, In<T> dy, const Cache& cache, Out<T>* dx = nullptr) {
    check_shape(dy, cache.rows, C, "BatchNorm::backward output gradient");
    check_shape(x, cache.rows, C, "BatchNorm::backward input");
    if (dx) check_shape(*dx, cache.rows, C, "BatchNorm::backward input gradient");
    if (cache.batch_rows > 0 && cache.mode == Mode::train) {
      require(sync != nullptr, "BatchNorm::backward: the forward was synchronised over the ranks, this module no "
              "longer is");
      grad_sums(x, dy, cache, sync_grads_);
      sync_grads_.allreduce(*sync);
      if (dx) backward_with(x, dy, cache, sync_grads_, *dx);
      return;
    }
    const double* sums = grad_sums_of(x, dy, cache);
    for (Eigen::Index c = 0; c < C; ++c) {
      mean_(c) = static_cast<T>(sums[c]);      // sum dy
      rstd_(c) = static_cast<T>(sums[C + c]);  // sum dy xhat
    }
    weight.grad.row(0).array() += rstd_;
    bias.grad.row(0).array() += mean_;
    if (dx) input_gradient(x, dy, cache, cache.rows, *dx);
  }

  /// backward() for a batch cut into parts (see moments()): grad_sums() accumulates this part's dw, db and gives
  /// its sums, ChannelGradSums::combine the batch's, and backward_with() writes this part's dx from them.
  void grad_sums(In<T> x, In<T> dy, const Cache& cache, ChannelGradSums& out) {
    check_shape(dy, cache.rows, C, "BatchNorm::grad_sums output gradient");
    check_shape(x, cache.rows, C, "BatchNorm::grad_sums input");
    out.n = cache.rows;
    out.dy.resize(C);
    out.dy_xhat.resize(C);
    if (cache.rows == 0) {
      out.dy.setZero();
      out.dy_xhat.setZero();
      return;
    }
    const double* sums = grad_sums_of(x, dy, cache);
    for (Eigen::Index c = 0; c < C; ++c) {
      out.dy[c] = sums[c];
      out.dy_xhat[c] = sums[C + c];
      weight.grad(0, c) += static_cast<T>(sums[C + c]);
      bias.grad(0, c) += static_cast<T>(sums[c]);
    }
  }
  void backward_with(In<T> x, In<T> dy, const Cache& cache, const ChannelGradSums& batch, Out<T> dx) {
    check_shape(dy, cache.rows, C, "BatchNorm::backward_with output gradient");
    check_shape(x, cache.rows, C, "BatchNorm::backward_with input");
    check_shape(dx, cache.rows, C, "BatchNorm::backward_with input gradient");
    require(batch.dy.size() == C && batch.n > 0, "BatchNorm::backward_with: gradient sums of ", batch.dy.size(),
            " channels over ", batch.n, " rows for a layer of ", C, " channels");
    for (Eigen::Index c = 0; c < C; ++c) {
      mean_(c) = static_cast<T>(batch.dy[c]);
      rstd_(c) = static_cast<T>(batch.dy_xhat[c]);
    }
    input_gradient(x, dy, cache, batch.n, dx);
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

  // mean_ = the rows' mean (as T); returns the per-channel sums of squared deviations from it (double, in
  // reduce_.sums). With out: both in double, the deviations corrected to the exact mean of the rows.
  const double* moments_of(In<T> x, ChannelMoments* out) {
    const Eigen::Index n = x.rows();
    const double* col_sums = column_sums<T>(x, reduce_);
    for (Eigen::Index c = 0; c < C; ++c) mean_(c) = static_cast<T>(col_sums[c] / static_cast<double>(n));
    if (out)
      for (Eigen::Index c = 0; c < C; ++c) out->mean[c] = col_sums[c] / static_cast<double>(n);
    double* sums = reduce_.sums.data(C);
    const auto& mean = mean_;
    reduce_row_blocks<double>(n, C, reduce_.partials, sums, [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
      Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> a(acc, C);
      for (Eigen::Index r = r0; r < r1; ++r) a += (x.row(r).array() - mean).template cast<double>().square();
    });
    if (out)
      for (Eigen::Index c = 0; c < C; ++c) {
        const double d = out->mean[c] - static_cast<double>(mean_(c));
        out->m2[c] = std::max(0.0, sums[c] - static_cast<double>(n) * d * d);
      }
    return sums;
  }
  void set_batch_stats(const ChannelMoments& batch, const char* what) {
    require(batch.mean.size() == C && batch.m2.size() == C && batch.n > 1, what, ": statistics of ",
            batch.mean.size(), " channels over ", batch.n, " rows for a layer of ", C,
            " channels (training needs 2 or more rows)");
    for (Eigen::Index c = 0; c < C; ++c) {
      mean_(c) = static_cast<T>(batch.mean[c]);
      var_(c) = static_cast<T>(batch.m2[c] / static_cast<double>(batch.n));
    }
  }
  // the running statistics move toward mean_ and the unbiased var_ of n rows
  void track_stats(Eigen::Index n) {
    const T unbias = static_cast<T>(n) / static_cast<T>(n - 1);
    running_mean.value.row(0).array() = (T(1) - momentum) * running_mean.value.row(0).array() + momentum * mean_;
    running_var.value.row(0).array() = (T(1) - momentum) * running_var.value.row(0).array() + momentum * var_ * unbias;
    ++num_batches_tracked;
  }
  // y = (x - mean_) / sqrt(var_ + eps) * weight + bias, and the cache
  void normalise(In<T> x, Out<T> y, Mode mode, Cache* cache) {
    const Eigen::Index n = x.rows();
    rstd_ = (var_ + eps).rsqrt();
    scale_ = rstd_ * weight.value.row(0).array();
    shift_ = bias.value.row(0).array() - mean_ * scale_;
    for_row_chunks(n, C, [&](Eigen::Index r0, Eigen::Index r1) {
      for (Eigen::Index r = r0; r < r1; ++r) y.row(r) = (x.row(r).array() * scale_ + shift_).matrix();
    });
    if (cache) {
      cache->mean.row(0) = mean_.matrix();
      cache->rstd.row(0) = rstd_.matrix();
      cache->mode = mode;
      cache->rows = n;
      cache->batch_rows = 0;
    }
  }
  // reduce_.sums: [sum dy ; sum dy * xhat] (2C values, double)
  const double* grad_sums_of(In<T> x, In<T> dy, const Cache& cache) {
    const Eigen::Index n = cache.rows;
    const auto mean = cache.mean.row(0).array();
    const auto rstd = cache.rstd.row(0).array();
    double* sums = reduce_.sums.data(2 * C);
    reduce_row_blocks<double>(n, 2 * C, reduce_.partials, sums, [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
      Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> a(acc, C), a2(acc + C, C);
      for (Eigen::Index r = r0; r < r1; ++r) {
        const auto dyr = dy.row(r).array();
        a += dyr.template cast<double>();
        a2 += (dyr * (x.row(r).array() - mean) * rstd).template cast<double>();
      }
    });
    return sums;
  }
  // dx from mean_ = sum dy and rstd_ = sum dy xhat over the batch's n rows: w rstd (dy - mean(dy) - xhat
  // mean(dy xhat)) in training, w rstd dy in evaluation
  void input_gradient(In<T> x, In<T> dy, const Cache& cache, Eigen::Index n, Out<T> dx) {
    const Eigen::Index rows = cache.rows;
    const auto mean = cache.mean.row(0).array();
    const auto rstd = cache.rstd.row(0).array();
    scale_ = weight.value.row(0).array() * rstd;
    const auto& wr = scale_;
    if (cache.mode == Mode::eval) {
      for_row_chunks(rows, C, [&](Eigen::Index r0, Eigen::Index r1) {
        for (Eigen::Index r = r0; r < r1; ++r) dx.row(r) = (dy.row(r).array() * wr).matrix();
      });
      return;
    }
    shift_ = mean_ / static_cast<T>(n);
    var_ = rstd_ / static_cast<T>(n);
    const auto& m1 = shift_;
    const auto& m2 = var_;
    for_row_chunks(rows, C, [&](Eigen::Index r0, Eigen::Index r1) {
      for (Eigen::Index r = r0; r < r1; ++r) {
        const auto xhat = (x.row(r).array() - mean) * rstd;
        dx.row(r) = (wr * (dy.row(r).array() - m1 - xhat * m2)).matrix();
      }
    });
  }

  RowArray mean_ = RowArray::Zero(C), rstd_ = RowArray::Zero(C), var_ = RowArray::Zero(C), scale_ = RowArray::Zero(C),
           shift_ = RowArray::Zero(C);
  ReduceScratch reduce_;  // the column sums (statistics in forward, gradients in backward)
  ChannelMoments sync_moments_;  // a synchronised forward's statistics over every rank
  ChannelGradSums sync_grads_;   // and its backward's gradient sums
};

}  // namespace pprl::nn
