#pragma once
// Multi-head self-attention with torch.nn.MultiheadAttention's semantics (batch_first): a packed in-projection
// with bias, scale 1/sqrt(head dim), softmax over keys, attention-probability dropout, and an output projection.
// Rows are sample-major: row b*L + t is token t of sample b.
#include <cmath>
#include <limits>
#include <string>
#include <type_traits>

#include "pprl/core/parallel.hpp"
#include "pprl/nn/activation.hpp"
#include "pprl/nn/attention_kernels.hpp"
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
  /// Whether the per-head products take the register-tiled float kernels (attention_kernels.hpp) rather than
  /// Eigen's: float in a build with AVX-512.
#if defined(__AVX512F__)
  static constexpr bool fast_heads = std::is_same_v<T, float>;
#else
  static constexpr bool fast_heads = false;
#endif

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
    // the fast path's K^T of one head, a head_dim x Lp block per thread of the team
    const Eigen::Index Lp = (L + 15) / 16 * 16;
    [[maybe_unused]] T* kt_all =
        fast_heads ? work_t_.data(static_cast<std::size_t>(parallel_team(batch * Heads) * head_dim * Lp)) : nullptr;
    parallel_for(batch * Heads, 0, [&](std::int64_t bh) {
      const Eigen::Index b = bh / Heads, h = bh % Heads;
      const auto q = qkv.block(b * L, h * head_dim, L, head_dim);
      const auto k = qkv.block(b * L, D + h * head_dim, L, head_dim);
      const auto v = qkv.block(b * L, 2 * D + h * head_dim, L, head_dim);
      MatMap<T> p(probs + bh * L * L, L, L);
      if constexpr (fast_heads) {
#if defined(__AVX512F__)
        float* kt = kt_all + thread_index() * head_dim * Lp;
        detail::transpose_block(k.data(), 3 * D, static_cast<int>(L), head_dim, kt, Lp);
        detail::small_gemm(static_cast<int>(L), static_cast<int>(L), head_dim, q.data(), 3 * D, 1, kt, Lp, p.data(),
                           L, scale);
#endif
      } else {
        p.noalias() = (q * scale) * k.transpose();
      }
      for (Eigen::Index i = 0; i < L; ++i) {
        if (!mask.empty())
          for (Eigen::Index j = 0; j < L; ++j)
            if (mask.masked(b, L, i, j)) p(i, j) = -std::numeric_limits<T>::infinity();
        bool attends = true;
        if constexpr (fast_heads) {
#if defined(__AVX512F__)
          attends = detail::softmax_row(p.data() + i * L, static_cast<int>(L));
#endif
        } else {
          const T mx = p.row(i).maxCoeff();
          attends = mx != -std::numeric_limits<T>::infinity();
          if (attends) {
            auto row = p.row(i).array();
            row = (row - mx).exp();
            row /= row.sum();
          }
        }
        if (!attends)
          throw InvalidArgument(pprl::detail::cat("MultiheadAttention: query ", i, " of sample ", b,
                                                  " may attend to no key (every key is masked)"));
      }
      MatMap<T> pd(dropped + bh * L * L, L, L);
      if (c.dropout_active) {
        Rng local(drop_seed + 0x9E3779B97F4A7C15ull * static_cast<std::uint64_t>(bh + 1));
        const T keep_scale = static_cast<T>(1.0 / (1.0 - dropout));
        for (Eigen::Index e = 0; e < L * L; ++e) pd.data()[e] = local.uniform() < dropout ? T(0) : p.data()[e] * keep_scale;
      }
      auto out = heads.block(b * L, h * head_dim, L, head_dim);
      if constexpr (fast_heads) {
#if defined(__AVX512F__)
        detail::small_gemm(static_cast<int>(L), head_dim, static_cast<int>(L), pd.data(), L, 1, v.data(), 3 * D,
                           out.data(), D, 1.0f);
#endif
      } else {
        out.noalias() = pd * v;
      }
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
    const Eigen::Index dp_size = (L * L + align - 1) / align * align;
    // the fast path's V^T of one head (head_dim x Lp) follows each thread's score gradient
    const Eigen::Index Lp = (L + 15) / 16 * 16;
    const Eigen::Index dp_stride = dp_size + (fast_heads ? head_dim * Lp : 0);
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
      auto dq = dqkv.block(b * L, h * head_dim, L, head_dim);
      auto dk = dqkv.block(b * L, D + h * head_dim, L, head_dim);
      auto dv = dqkv.block(b * L, 2 * D + h * head_dim, L, head_dim);
      if constexpr (fast_heads) {
#if defined(__AVX512F__)
        const int l = static_cast<int>(L);
        float* vt = dp.data() + dp_size;
        detail::small_gemm(l, head_dim, l, pd.data(), 1, L, dout.data(), D, dv.data(), 3 * D, 1.0f);  // Pd^T dO
        detail::transpose_block(v.data(), 3 * D, l, head_dim, vt, Lp);
        detail::small_gemm(l, l, head_dim, dout.data(), D, 1, vt, Lp, dp.data(), L, 1.0f);  // dO V^T
        for (int i = 0; i < l; ++i)
          detail::softmax_backward_row(dp.data() + i * L, p.data() + i * L, c.dropout_active ? pd.data() + i * L : nullptr,
                                       keep_scale, l, scale);
        detail::small_gemm(l, head_dim, l, dp.data(), L, 1, k.data(), 3 * D, dq.data(), 3 * D, 1.0f);  // dS K
        detail::small_gemm(l, head_dim, l, dp.data(), 1, L, q.data(), 3 * D, dk.data(), 3 * D, 1.0f);  // dS^T Q
#endif
      } else {
        dv.noalias() = pd.transpose() * dout;
        dp.noalias() = dout * v.transpose();
        if (c.dropout_active) {  // d(dropped)/d(p) is the kept mask times 1/(1-p)
          for (Eigen::Index e = 0; e < L * L; ++e) dp.data()[e] = pd.data()[e] != T(0) ? dp.data()[e] * keep_scale : T(0);
        }
        // softmax backward: dS = P * (dP - rowsum(dP * P)), then the 1/sqrt(dh) of the scores
        for (Eigen::Index i = 0; i < L; ++i) {
          const T dot = (dp.row(i).array() * p.row(i).array()).sum();
          dp.row(i).array() = p.row(i).array() * (dp.row(i).array() - dot) * scale;
        }
        dq.noalias() = dp * k;
        dk.noalias() = dp.transpose() * q;
      }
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
  Workspace<T> work_t_;  // the fast path's per-thread K^T in forward
  ReduceScratch reduce_;  // the in-projection bias gradient's column sums
};

}  // namespace pprl::nn
