#pragma once
// Transformer blocks in two styles (a policy): the PointPatchRL reference's "normalised residual" block, whose
// residuals start from the normalised tensors,
//   h = LN1(x); h = h + MHA(h); h2 = LN2(h); out = h2 + MLP(h2),
// and the standard pre-norm block, out = y + MLP(LN2(y)) with y = x + MHA(LN1(x)).
// The MLP is Linear(D -> R*D), activation, dropout, Linear(R*D -> D) (PyG's MLP with plain last layer).
#include <string>

#include "pprl/nn/activation.hpp"
#include "pprl/nn/attention.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/norm.hpp"

namespace pprl::nn {

/// The reference block: residuals taken from the normalised tensors (PointPatchRL's TransformerBlock).
struct NormalisedResidual {};
/// The standard pre-norm block (x + MHA(LN1(x)), then + MLP(LN2(.))).
struct PreNorm {};

/// One transformer block of width D, Heads heads and MLP ratio MlpRatio, in the given Style.
template <int D, int Heads, int MlpRatio, class Style = NormalisedResidual, class Act = GELU, class T = float>
struct TransformerBlock {
  static_assert(std::is_same_v<Style, NormalisedResidual> || std::is_same_v<Style, PreNorm>,
                "TransformerBlock: Style is NormalisedResidual or PreNorm");
  static constexpr int width = D;
  static constexpr int hidden = MlpRatio * D;
  using scalar_type = T;
  using style = Style;

  LayerNorm<D, T> norm1;
  MultiheadAttention<D, Heads, T> attn;
  LayerNorm<D, T> norm2;
  Linear<D, MlpRatio * D, T> fc1;
  Linear<MlpRatio * D, D, T> fc2;
  Dropout<T> mlp_dropout;

  /// Everything backward needs (the block input itself is passed to backward by the caller).
  struct Cache {
    typename LayerNorm<D, T>::Cache ln1, ln2;
    typename MultiheadAttention<D, Heads, T>::Cache attn;
    typename Dropout<T>::Cache drop;
    Workspace<T> h, y, h2, u, g;
    Eigen::Index rows = 0;
  };

  TransformerBlock() = default;
  /// Initialises the linear layers with `init`, the attention as PyTorch does, LayerNorms to (1, 0).
  explicit TransformerBlock(Rng& rng, Init init = Init::torch_default) { reset(rng, init); }
  void reset(Rng& rng, Init init = Init::torch_default) {
    attn.reset(rng);
    fc1.reset(rng, init);
    fc2.reset(rng, init);
  }
  /// Sets the attention-probability and MLP dropout (the reference's PPRL+Aux uses 0.1 for both).
  void set_dropout(double attn_p, double mlp_p, std::uint64_t seed) {
    attn.dropout = attn_p;
    attn.rng.reseed(seed);
    mlp_dropout = Dropout<T>(mlp_p, seed + 1);
  }

  /// out = block(x) for `batch` samples of `length` tokens (rows sample-major). x and out may not alias.
  void forward(In<T> x, Out<T> out, Eigen::Index batch, Eigen::Index length, const AttentionMask& mask, Mode mode,
               Cache* cache_in = nullptr) {
    const Eigen::Index N = batch * length;
    check_shape(x, N, D, "TransformerBlock::forward input");
    check_shape(out, N, D, "TransformerBlock::forward output");
    Cache& c = cache_in ? *cache_in : scratch_;
    c.rows = N;
    MatMap<T> h = c.h.view(N, D), y = c.y.view(N, D), h2 = c.h2.view(N, D);
    MatMap<T> u = c.u.view(N, hidden), g = c.g.view(N, hidden);
    norm1.forward(x, h, &c.ln1);
    attn.forward(h, y, batch, length, mask, mode, &c.attn);
    if constexpr (std::is_same_v<Style, NormalisedResidual>)
      add_rows(y, h);
    else
      add_rows(y, x);
    norm2.forward(y, h2, &c.ln2);
    fc1.forward(h2, u);
    activation_forward<Act>(u.data(), g.data(), static_cast<std::size_t>(u.size()));
    mlp_dropout.forward(g.data(), g.data(), static_cast<std::size_t>(g.size()), mode, &c.drop);
    fc2.forward(g, out);
    if constexpr (std::is_same_v<Style, NormalisedResidual>)
      add_rows(out, h2);
    else
      add_rows(out, y);
  }

  /// Accumulates every parameter gradient and writes dx when given; x is the forward input.
  void backward(In<T> x, In<T> dout, Cache& c, Out<T>* dx = nullptr) {
    const Eigen::Index N = c.rows;
    check_shape(dout, N, D, "TransformerBlock::backward output gradient");
    const MatMap<T> h = c.h.view(N, D), y = c.y.view(N, D), h2 = c.h2.view(N, D);
    const MatMap<T> u = c.u.view(N, hidden), g = c.g.view(N, hidden);
    MatMap<T> dg = w_dg_.view(N, hidden);
    MatMap<T> dh2 = w_dh2_.view(N, D), dy = w_dy_.view(N, D), dh = w_dh_.view(N, D);
    // MLP branch
    Out<T> dg_out(dg);
    fc2.backward(g, dout, &dg_out);
    mlp_dropout.backward(dg.data(), dg.data(), static_cast<std::size_t>(dg.size()), c.drop);
    activation_backward_from_input(u, dg);  // g holds the dropped-out activation, so work from u
    Out<T> dh2_out(dh2);
    fc1.backward(h2, dg, &dh2_out);
    if constexpr (std::is_same_v<Style, NormalisedResidual>) {
      add_rows(dh2, dout);  // out = h2 + MLP(h2)
      Out<T> dy_out(dy);
      norm2.backward(y, dh2, c.ln2, &dy_out);
      // y = h + attn(h)
      Out<T> dh_out(dh);
      attn.backward(h, dy, c.attn, &dh_out);
      add_rows(dh, dy);
    } else {
      Out<T> dy_out(dy);
      norm2.backward(y, dh2, c.ln2, &dy_out);
      add_rows(dy, dout);
      Out<T> dh_out(dh);
      attn.backward(h, dy, c.attn, &dh_out);
    }
    if (dx) {
      check_shape(*dx, N, D, "TransformerBlock::backward input gradient");
      norm1.backward(x, dh, c.ln1, dx);
      if constexpr (std::is_same_v<Style, PreNorm>) add_rows(*dx, dy);
    } else {
      norm1.backward(x, dh, c.ln1, nullptr);
    }
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    norm1.for_each_param(f, prefix + "norm1.");
    attn.for_each_param(f, prefix + "attn.");
    norm2.for_each_param(f, prefix + "norm2.");
    fc1.for_each_param(f, prefix + "mlp.lins.0.");
    fc2.for_each_param(f, prefix + "mlp.lins.1.");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  /// Visits the dropout generators (attention and MLP).
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    attn.for_each_rng(f, prefix + "attn.");
    f(prefix + "mlp.dropout_rng", mlp_dropout.rng);
  }

  /// Multiply-accumulates of the linear layers per token (attention scores excluded).
  static constexpr double linear_macs_per_token() { return 4.0 * D * D + 2.0 * D * hidden; }

 private:
  // a += b over D-wide rows (residual connections), cut among the threads when large
  template <class A, class B>
  static void add_rows(A& a, const B& b) {
    for_row_chunks(a.rows(), D, [&](Eigen::Index r0, Eigen::Index r1) {
      a.middleRows(r0, r1 - r0) += b.middleRows(r0, r1 - r0);
    });
  }
  // dg = dg * Act'(u), computing Act(u) again only for the activations whose derivative needs it.
  void activation_backward_from_input(const MatMap<T>& u, MatMap<T>& dg) {
    const auto n = static_cast<std::size_t>(u.size());
    const T* act = u.data();
    if constexpr (Act::needs_output) {
      T* buf = w_act_.data(n);
      activation_forward<Act>(u.data(), buf, n);
      act = buf;
    }
    activation_backward<Act>(u.data(), act, dg.data(), dg.data(), n);
  }
  Cache scratch_;
  Workspace<T> w_dg_, w_dh2_, w_dy_, w_dh_, w_act_;
};

}  // namespace pprl::nn
