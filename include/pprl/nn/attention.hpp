#pragma once
// Multi-head self-attention with torch.nn.MultiheadAttention's semantics (batch_first): a packed in-projection
// with bias, scale 1/sqrt(head dim), softmax over keys, attention-probability dropout, and an output projection.
// Rows are sample-major: row b*L + t is token t of sample b.
#include <cmath>
#include <limits>
#include <string>

#include "pprl/core/parallel.hpp"
#include "pprl/nn/activation.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// Which keys each query may not see (PyTorch's convention: true = masked). Either pointer may be null.
struct AttentionMask {
  const bool* key_padding = nullptr;  ///< [B, L]: key t of sample b is padding
  const bool* attn = nullptr;         ///< [B, L, L]: query i of sample b may not attend key j (same for all heads)
  bool masked(Eigen::Index b, Eigen::Index L, Eigen::Index i, Eigen::Index j) const {
    return (key_padding && key_padding[b * L + j]) || (attn && attn[(b * L + i) * L + j]);
  }
  bool empty() const { return !key_padding && !attn; }
};

/// nn.MultiheadAttention(D, Heads, bias=True, batch_first=True) used as self-attention (q = k = v = x).
template <int D, int Heads, class T = float>
struct MultiheadAttention {
  static_assert(D % Heads == 0, "MultiheadAttention: the embedding width must be divisible by the number of heads");
  static constexpr int embed_dim = D;
  static constexpr int num_heads = Heads;
  static constexpr int head_dim = D / Heads;
  using scalar_type = T;

  Param<T> in_proj_weight = Param<T>::matrix(3 * D, D);
  Param<T> in_proj_bias = Param<T>::vector(3 * D);
  Linear<D, D, T> out_proj;
  double dropout = 0.0;  ///< attention-probability dropout (training only)
  Rng rng{0};

  /// Activations kept for backward.
  struct Cache {
    Workspace<T> qkv, probs, dropped, heads;
    Eigen::Index batch = 0, length = 0;
    AttentionMask mask;
    bool dropout_active = false;
  };

  MultiheadAttention() = default;
  explicit MultiheadAttention(Rng& init_rng) { reset(init_rng); }

  /// PyTorch's initialisation: xavier-uniform in-projection, zero biases; the out-projection keeps
  /// nn.Linear's default weight (bias zeroed by MHA's _reset_parameters).
  void reset(Rng& init_rng) {
    const double bound = std::sqrt(6.0 / (D + 3.0 * D));
    fill_uniform(in_proj_weight.value, init_rng, -bound, bound);
    in_proj_bias.value.setZero();
    out_proj.reset(init_rng, Init::torch_default);
    out_proj.bias.value.setZero();
  }

  /// y = MHA(x) for `batch` samples of `length` tokens; x and y are [batch*length, D].
  void forward(In<T> x, Out<T> y, Eigen::Index batch, Eigen::Index length, const AttentionMask& mask, Mode mode,
               Cache* cache_in = nullptr) {
    check_shape(x, batch * length, D, "MultiheadAttention::forward input");
    check_shape(y, batch * length, D, "MultiheadAttention::forward output");
    Cache& c = cache_in ? *cache_in : scratch_cache_;
    const Eigen::Index N = batch * length, L = length;
    c.batch = batch;
    c.length = length;
    c.mask = mask;
    c.dropout_active = mode == Mode::train && dropout > 0.0;
    MatMap<T> qkv = c.qkv.view(N, 3 * D);
    // the bias added in the product's last store; the weight through its inference pack in an nn::Frozen
    matmul_nt<T>(x, in_proj_weight, qkv, in_proj_bias.value.data());
    MatMap<T> heads = c.heads.view(N, D);
    T* probs = c.probs.data(static_cast<std::size_t>(batch * Heads * L * L));
    T* dropped = c.dropout_active ? c.dropped.data(static_cast<std::size_t>(batch * Heads * L * L)) : probs;
    const std::uint64_t drop_seed = c.dropout_active ? rng() : 0;
    const T scale = T(1) / std::sqrt(static_cast<T>(head_dim));
    parallel_for(batch * Heads, 0, [&](std::int64_t bh) {
      const Eigen::Index b = bh / Heads, h = bh % Heads;
      const auto q = qkv.block(b * L, h * head_dim, L, head_dim);
      const auto k = qkv.block(b * L, D + h * head_dim, L, head_dim);
      const auto v = qkv.block(b * L, 2 * D + h * head_dim, L, head_dim);
      MatMap<T> p(probs + bh * L * L, L, L);
      p.noalias() = (q * scale) * k.transpose();
      for (Eigen::Index i = 0; i < L; ++i) {
        T mx = -std::numeric_limits<T>::infinity();
        for (Eigen::Index j = 0; j < L; ++j) {
          if (!mask.empty() && mask.masked(b, L, i, j)) p(i, j) = -std::numeric_limits<T>::infinity();
          mx = std::max(mx, p(i, j));
        }
        if (mx == -std::numeric_limits<T>::infinity())
          throw InvalidArgument(pprl::detail::cat("MultiheadAttention: query ", i, " of sample ", b,
                                                  " may attend to no key (every key is masked)"));
        auto row = p.row(i).array();
        row = (row - mx).exp();
        row /= row.sum();
      }
      MatMap<T> pd(dropped + bh * L * L, L, L);
      if (c.dropout_active) {
        Rng local(drop_seed + 0x9E3779B97F4A7C15ull * static_cast<std::uint64_t>(bh + 1));
        const T keep_scale = static_cast<T>(1.0 / (1.0 - dropout));
        for (Eigen::Index e = 0; e < L * L; ++e) pd.data()[e] = local.uniform() < dropout ? T(0) : p.data()[e] * keep_scale;
      }
      heads.block(b * L, h * head_dim, L, head_dim).noalias() = pd * v;
    });
    out_proj.forward(heads, y);
  }

  /// Accumulates the parameter gradients and writes dx when given. x is the forward input.
  void backward(In<T> x, In<T> dy, Cache& c, Out<T>* dx = nullptr) {
    const Eigen::Index N = c.batch * c.length, L = c.length, batch = c.batch;
    check_shape(dy, N, D, "MultiheadAttention::backward output gradient");
    const MatMap<T> heads(c.heads.view(N, D));
    MatMap<T> dheads = work_dheads_.view(N, D);
    Out<T> dheads_out(dheads);
    out_proj.backward(heads, dy, &dheads_out);
    const MatMap<T> qkv(c.qkv.view(N, 3 * D));
    MatMap<T> dqkv = work_dqkv_.view(N, 3 * D);
    const T* probs = c.probs.data();
    const T* dropped = c.dropout_active ? c.dropped.data() : probs;
    const T scale = T(1) / std::sqrt(static_cast<T>(head_dim));
    const T keep_scale = c.dropout_active ? static_cast<T>(1.0 / (1.0 - dropout)) : T(1);
    // one L x L score-gradient scratch per thread of the team, each 64-byte aligned (as a Workspace of its own:
    // Eigen's reductions then peel the same way whichever thread runs an item)
    constexpr Eigen::Index align = 64 / static_cast<Eigen::Index>(sizeof(T)) > 0 ? 64 / static_cast<Eigen::Index>(sizeof(T)) : 1;
    const Eigen::Index dp_stride = (L * L + align - 1) / align * align;
    T* dp_all = work_dp_.data(static_cast<std::size_t>(parallel_team(batch * Heads) * dp_stride));
    parallel_for(batch * Heads, 0, [&](std::int64_t bh) {
      const Eigen::Index b = bh / Heads, h = bh % Heads;
      const auto q = qkv.block(b * L, h * head_dim, L, head_dim);
      const auto k = qkv.block(b * L, D + h * head_dim, L, head_dim);
      const auto v = qkv.block(b * L, 2 * D + h * head_dim, L, head_dim);
      const auto dout = dheads.block(b * L, h * head_dim, L, head_dim);
      const CMatMap<T> p(probs + bh * L * L, L, L);
      const CMatMap<T> pd(dropped + bh * L * L, L, L);
      MatMap<T> dp(dp_all + thread_index() * dp_stride, L, L);
      dqkv.block(b * L, 2 * D + h * head_dim, L, head_dim).noalias() = pd.transpose() * dout;
      dp.noalias() = dout * v.transpose();
      if (c.dropout_active) {  // d(dropped)/d(p) is the kept mask times 1/(1-p)
        for (Eigen::Index e = 0; e < L * L; ++e) dp.data()[e] = pd.data()[e] != T(0) ? dp.data()[e] * keep_scale : T(0);
      }
      // softmax backward: dS = P * (dP - rowsum(dP * P)), then the 1/sqrt(dh) of the scores
      for (Eigen::Index i = 0; i < L; ++i) {
        const T dot = (dp.row(i).array() * p.row(i).array()).sum();
        dp.row(i).array() = p.row(i).array() * (dp.row(i).array() - dot) * scale;
      }
      dqkv.block(b * L, h * head_dim, L, head_dim).noalias() = dp * k;
      dqkv.block(b * L, D + h * head_dim, L, head_dim).noalias() = dp.transpose() * q;
    });
    matmul_tn<T>(dqkv, x, in_proj_weight.grad, /*accumulate=*/true);
    add_column_sums<T>(dqkv, in_proj_bias.grad.row(0), reduce_);
    if (dx) {
      check_shape(*dx, N, D, "MultiheadAttention::backward input gradient");
      matmul_nn<T>(dqkv, in_proj_weight.value, *dx);
    }
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    f(prefix + "in_proj_weight", in_proj_weight);
    f(prefix + "in_proj_bias", in_proj_bias);
    out_proj.for_each_param(f, prefix + "out_proj.");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  /// Visits (name, generator) pairs: the dropout generator (for checkpoints of the training state).
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    f(prefix + "dropout_rng", rng);
  }

 private:
  Cache scratch_cache_;  // used by inference calls without a cache
  Workspace<T> work_dheads_, work_dqkv_, work_dp_;
  ReduceScratch reduce_;  // the in-projection bias gradient's column sums
};

}  // namespace pprl::nn
