#pragma once
// The PointPatchRL encoder (Gyenes et al., CoRL 2024, sec. 3.1-3.2): sampler -> grouper -> tokenizer ->
// transformer (sinusoidal embedding of the centres added before every block) -> sequence pooling, and the
// low-dimensional state projected by one Linear to D and concatenated. Composed by policies; the widths are
// compile-time, the numbers of points, patches and samples runtime.
#include <array>
#include <string>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/encoder/policies.hpp"
#include "pprl/encoder/tokenizer.hpp"
#include "pprl/nn/pooling.hpp"
#include "pprl/nn/positional.hpp"
#include "pprl/nn/optim.hpp"
#include "pprl/nn/transformer.hpp"

namespace pprl::encoder {

/// A stack of Depth transformer blocks with the positional embedding added before every block
/// (x = block(x + pos)), as the reference's TransformerEncoder; no final norm.
template <int D, int Depth, int Heads, int MlpRatio, class Style = nn::NormalisedResidual, class Act = nn::GELU,
          class T = float>
struct Transformer {
  static constexpr int width = D;
  static constexpr int depth = Depth;
  static constexpr int heads = Heads;
  static constexpr int mlp_ratio = MlpRatio;
  using scalar_type = T;
  using Block = nn::TransformerBlock<D, Heads, MlpRatio, Style, Act, T>;
  /// The same stack with another depth (the PPRL+Aux decoder mirrors the encoder's blocks).
  template <int NewDepth>
  using with_depth = Transformer<D, NewDepth, Heads, MlpRatio, Style, Act, T>;
  std::array<Block, Depth> blocks;

  /// Block inputs (x + pos) and block caches.
  struct Cache {
    std::array<Workspace<T>, Depth> inputs;
    std::array<typename Block::Cache, Depth> blocks;
    Workspace<T> out;
    Eigen::Index rows = 0, batch = 0, length = 0;
  };

  void reset(Rng& rng) {
    for (auto& b : blocks) b.reset(rng);
  }
  void set_dropout(double attn_p, double mlp_p, std::uint64_t seed) {
    for (int i = 0; i < Depth; ++i) blocks[i].set_dropout(attn_p, mlp_p, seed + 2 * static_cast<std::uint64_t>(i));
  }

  /// y = blocks(x) with pos added before each block; x, pos, y: [batch*length, D].
  void forward(In<T> x, In<T> pos, Out<T> y, Eigen::Index batch, Eigen::Index length, const nn::AttentionMask& mask,
               Mode mode, Cache* cache_in = nullptr) {
    const Eigen::Index N = batch * length;
    nn::check_shape(x, N, D, "Transformer::forward input");
    nn::check_shape(pos, N, D, "Transformer::forward positions");
    Cache& c = cache_in ? *cache_in : scratch_;
    c.rows = N;
    c.batch = batch;
    c.length = length;
    MatMap<T> cur = c.out.view(N, D);
    cur = x;
    for (int i = 0; i < Depth; ++i) {
      MatMap<T> in = c.inputs[i].view(N, D);
      in = cur + pos;
      blocks[i].forward(in, cur, batch, length, mask, mode, &c.blocks[i]);
    }
    y = cur;
  }

  /// Accumulates the block gradients; writes dx (the gradient w.r.t. x, and so w.r.t. x + pos) when given.
  void backward(In<T> dy, Cache& c, Out<T>* dx = nullptr) {
    const Eigen::Index N = c.rows;
    MatMap<T> g = w_g_.view(N, D), g2 = w_g2_.view(N, D);
    g = dy;
    for (int i = Depth - 1; i >= 0; --i) {
      const MatMap<T> in = c.inputs[i].view(N, D);
      if (i == 0 && !dx) {
        blocks[i].backward(in, g, c.blocks[i], nullptr);
        return;
      }
      Out<T> g2o(g2);
      blocks[i].backward(in, g, c.blocks[i], &g2o);
      g.swap(g2);
    }
    *dx = g;
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    for (int i = 0; i < Depth; ++i) blocks[i].for_each_param(f, prefix + "blocks." + std::to_string(i) + ".");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    for (int i = 0; i < Depth; ++i) blocks[i].for_each_rng(f, prefix + "blocks." + std::to_string(i) + ".");
  }

 private:
  Cache scratch_;
  Workspace<T> w_g_, w_g2_;
};

/// The encoder: patches a ragged batch of clouds, tokenises, encodes and pools them, and appends the projected
/// state. Output: [B, D] (no state) or [B, 2D] ([cloud embedding ; Linear(state)]), 768 values at the paper's
/// setting.
template <Sampler SamplerT, Grouper GrouperT, class TokenizerT, class TransformerT, class PoolingT, int StateDim = 0,
          Padding PaddingT = MaskedPadding>
class PointPatchEncoder {
 public:
  using Tokenizer = TokenizerT;
  using T = typename Tokenizer::scalar_type;
  static constexpr int D = TransformerT::width;
  static constexpr int K = GrouperT::group_size;
  static constexpr int P = Tokenizer::point_features;
  static constexpr int state_dim = StateDim;
  using TransformerType = TransformerT;
  using PaddingType = PaddingT;
  static constexpr int output_width = StateDim > 0 ? 2 * D : D;
  static_assert(Tokenizer::token_width == TransformerT::width,
                "PointPatchEncoder: the tokenizer's token width differs from the transformer's width");
  static_assert(PoolingT::width == TransformerT::width,
                "PointPatchEncoder: the pooling width differs from the transformer's width");
  static_assert(StateDim >= 0, "PointPatchEncoder: StateDim must be >= 0");

  SamplerT sampler;
  GrouperT grouper;
  Tokenizer tokenizer;
  TransformerT transformer;
  PoolingT pooling;
  nn::Linear<(StateDim > 0 ? StateDim : 1), D, T> state_embedder;
  nn::SinusoidalEmbedding<D, T> pos_embedder;
  Rng rng{0};  ///< draws random FPS starts

  /// Synchronised BatchNorm over the ranks of `world` in the tokenizer's training-mode forward and backward (when
  /// the tokenizer has BatchNorms; null: off).
  void set_batch_sync(Collective* world) {
    if constexpr (requires { tokenizer.set_batch_sync(world); }) tokenizer.set_batch_sync(world);
  }

  /// Everything backward needs.
  struct Cache {
    typename Tokenizer::Cache tokenizer;
    typename TransformerT::Cache transformer;
    typename PoolingT::Cache pooling;
    Workspace<T> points, tokens, padded, pos, encoded, state;
    std::vector<char> key_padding;
    std::vector<Index> token_row;  // padded row of each real token
    kernels::RaggedIndices centres;
    std::vector<Index> groups;
    Eigen::Index batch = 0, length = 0, patches = 0;
  };

  PointPatchEncoder() = default;
  /// Initialises as the reference: PyG Linear default for the tokenizer and the block MLPs, PyTorch's MHA
  /// init, trunc_normal(0.02) for the MHA out-projection and the pooling Linear, torch default for the state
  /// projection; LayerNorms (1, 0).
  explicit PointPatchEncoder(Rng& init, std::uint64_t sampling_seed = 0) : rng(sampling_seed) { reset(init); }
  void reset(Rng& init) {
    tokenizer.reset(init);
    transformer.reset(init);
    for (auto& b : transformer.blocks) b.attn.out_proj.reset(init, nn::Init::trunc_normal);
    pooling.attention.reset(init, nn::Init::trunc_normal);
    state_embedder.reset(init, nn::Init::torch_default);
  }

  /// Embeds a batch of clouds (of width W; colours are used when P is 6) and their states ([B, StateDim]; ignored
  /// when StateDim is 0) into out [B, output_width]. Keeps what backward needs when cache is given.
  template <int W, class S>
  void forward(CloudBatchView<W, S> batch, In<T> state, Out<T> out, Mode mode, Cache* cache_in = nullptr) {
    Cache& c = cache_in ? *cache_in : scratch_;
    patch(batch, state, out, c);
    tokenizer.forward(c.points.view(c.patches * K, P), c.tokens.view(c.patches, D), K, mode, &c.tokenizer);
    encode_tokens(batch, state, out, mode, c);
  }

  /// The forward of one part of a batch cut into parts that run apart (a sharded SAC update; training mode), in
  /// sync_points + 1 stages: the tokenizer's BatchNorms normalise with the whole batch's statistics, which the
  /// caller combines from the parts' between the stages (stage k < sync_points writes `part`, stage k > 0 reads
  /// `batch`; see MiniPointNet::forward_stage). The last stage writes out. The running statistics are left to
  /// track_stage() on the module that keeps them. With padding that is not masked (pads_to_batch), a cloud's
  /// embedding depends on the batch's longest sequence: after stage 0 the caller takes the longest over the parts
  /// (longest(c) of each) and passes it as `length` to the last stage, which pads every sequence to it, so that
  /// the parts compute the whole batch's embeddings. 0: the part's own longest.
  static constexpr int sync_points = Tokenizer::sync_points;
  static constexpr bool pads_to_batch = !PaddingT::masked;
  template <int W, class S>
  void forward_stage(int stage, CloudBatchView<W, S> batch, In<T> state, Out<T> out, Cache& c,
                     const nn::ChannelMoments* batch_stats, nn::ChannelMoments* part, Eigen::Index length = 0) {
    if (stage == 0) patch(batch, state, out, c);
    tokenizer.forward_stage(stage, c.points.view(c.patches * K, P), c.tokens.view(c.patches, D), K, c.tokenizer,
                            batch_stats, part);
    if (stage == sync_points) {
      if (length > 0) {
        require(length >= c.length, "PointPatchEncoder::forward_stage: length ", length,
                " is shorter than this part's longest sequence, ", c.length);
        c.length = length;
      }
      encode_tokens(batch, state, out, Mode::train, c);
    }
  }
  /// The longest patch sequence of the batch (or part) that the cache's forward patched.
  static Eigen::Index longest(const Cache& c) {
    Eigen::Index L = 0;
    for (Index b = 0; b < c.batch; ++b) L = std::max<Eigen::Index>(L, c.centres.count(b));
    return L;
  }
  void track_stage(int stage, const nn::ChannelMoments& batch_stats) { tokenizer.track_stage(stage, batch_stats); }

  /// Embeds clouds without a state (StateDim 0).
  template <int W, class S>
  void forward(CloudBatchView<W, S> batch, Out<T> out, Mode mode, Cache* cache = nullptr) {
    static_assert(StateDim == 0, "PointPatchEncoder: this encoder needs a state; pass one");
    Mat<T> none(batch.size(), 0);
    forward(batch, none, out, mode, cache);
  }

  /// Patches a batch: samples the centres (global point indices, per cloud), groups K points around each, and
  /// writes the patch points [patches*K, P] (xyz relative to the centre, then the point's rgb when P is 6).
  /// Validates the batch unless told it already was. Returns the number of patches. The PPRL+Aux reconstruction
  /// patches with this too (its own call, so a random start differs from the embedding's, as in the reference).
  template <int W, class S>
  Eigen::Index make_patches(CloudBatchView<W, S> batch, kernels::RaggedIndices& centres, std::vector<Index>& groups,
                            Workspace<T>& points, bool validated = false) {
    static_assert(P == 3 || W == 6, "PointPatchEncoder: a tokenizer with colour (P = 6) needs xyz+rgb clouds");
    if (!validated) validate(batch);
    // into the caller's buffers (which keep their capacity) when the policies offer it
    if constexpr (requires { sampler.sample(batch, rng, centres); })
      sampler.sample(batch, rng, centres);
    else
      centres = sampler.sample(batch, rng);
    if constexpr (requires { grouper.group(batch, centres, groups); })
      grouper.group(batch, centres, groups);
    else
      groups = grouper.group(batch, centres);
    const Eigen::Index G = static_cast<Eigen::Index>(centres.values.size());
    MatMap<T> pts = points.view(G * K, P);
    for (Eigen::Index g = 0; g < G; ++g) {
      const S* ctr = batch.data + centres.values[g] * W;
      for (int s = 0; s < K; ++s) {
        const S* p = batch.data + groups[g * K + s] * W;
        for (int k = 0; k < 3; ++k) pts(g * K + s, k) = static_cast<T>(p[k] - ctr[k]);
        for (int k = 3; k < P; ++k) pts(g * K + s, k) = static_cast<T>(p[k]);
      }
    }
    return G;
  }

  /// Accumulates every parameter gradient from the gradient of the output [B, output_width].
  void backward(In<T> dout, Cache& c) {
    backward_tokens(dout, c);
    tokenizer.backward(c.points.view(c.patches * K, P), w_dtok_.view(c.patches, D), c.tokenizer);
  }
  /// backward() of one part of a batch cut into parts (see forward_stage): stage 0 starts from dout, the
  /// tokenizer's BatchNorms take the batch's gradient sums between the stages.
  void backward_stage(int stage, In<T> dout, Cache& c, const nn::ChannelGradSums* batch_sums,
                      nn::ChannelGradSums* part) {
    if (stage == 0) backward_tokens(dout, c);
    tokenizer.backward_stage(stage, c.points.view(c.patches * K, P), w_dtok_.view(c.patches, D), c.tokenizer,
                             batch_sums, part);
  }

  /// PyTorch-style names: tokenizer.*, transformer_encoder.blocks.i.*, pooling.*, state_embedder.*.
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    tokenizer.for_each_param(f, prefix + "tokenizer.");
    transformer.for_each_param(f, prefix + "transformer_encoder.");
    pooling.for_each_param(f, prefix + "pooling.");
    if constexpr (StateDim > 0) state_embedder.for_each_param(f, prefix + "state_embedder.");
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    tokenizer.for_each_buffer(f, prefix + "tokenizer.");
  }
  /// Visits (name, generator) pairs: the FPS start generator and the blocks' dropout generators.
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    f(prefix + "sampler_rng", rng);
    transformer.for_each_rng(f, prefix + "transformer_encoder.");
  }

 private:
  template <int W, class S>
  void validate(CloudBatchView<W, S> batch) const {
    validate_structure(batch);
    for (Index b = 0; b < batch.size(); ++b) {
      const Index n = batch.cloud_size(b);
      if (n < K && GrouperT::short_cloud == kernels::ShortCloud::error)
        throw InvalidArgument(pprl::detail::cat("PointPatchEncoder: cloud ", b, " has ", n,
                                                " points, fewer than the patch size ", K));
      validate_values(batch.cloud(b), b);
    }
  }
  // checks, then samples and groups the patches (the cache's points, centres, sizes)
  template <int W, class S>
  void patch(CloudBatchView<W, S> batch, In<T> state, Out<T> out, Cache& c) {
    static_assert(P == 3 || W == 6, "PointPatchEncoder: a tokenizer with colour (P = 6) needs xyz+rgb clouds");
    validate(batch);
    const Eigen::Index B = batch.size();
    require<ShapeError>(out.rows() == B && out.cols() == output_width, "PointPatchEncoder: output must be [", B,
                        " x ", output_width, "], got [", out.rows(), " x ", out.cols(), "]");
    if constexpr (StateDim > 0) {
      if (state.rows() != B || state.cols() != StateDim)
        throw ShapeError(pprl::detail::cat("PointPatchEncoder: state must be [", B, " x ", StateDim,
                                           "] (one state vector of length ", StateDim, " per cloud), got [",
                                           state.rows(), " x ", state.cols(), "]"));
    }
    const Eigen::Index G = make_patches(batch, c.centres, c.groups, c.points, /*validated=*/true);
    Eigen::Index L = 0;
    for (Index b = 0; b < B; ++b) L = std::max<Eigen::Index>(L, c.centres.count(b));
    c.batch = B;
    c.length = L;
    c.patches = G;
  }
  // from the tokens: padding, positions, the transformer, pooling, the state's projection
  template <int W, class S>
  void encode_tokens(CloudBatchView<W, S> batch, In<T> state, Out<T> out, Mode mode, Cache& c) {
    const Eigen::Index B = c.batch, L = c.length, G = c.patches;
    MatMap<T> tok = c.tokens.view(G, D);
    // pad to [B, L]: tokens and centres hold the padding value; mask the padding when the policy says so
    const T pad = static_cast<T>(PaddingT::value);
    MatMap<T> x = c.padded.view(B * L, D), pos = c.pos.view(B * L, D);
    x.setConstant(pad);
    MatMap<T> ctr_xyz = w_ctr_.view(B * L, 3);
    ctr_xyz.setConstant(pad);
    c.key_padding.assign(static_cast<std::size_t>(B * L), 1);
    c.token_row.resize(static_cast<std::size_t>(G));
    for (Index b = 0; b < B; ++b)
      for (Index t = 0; t < c.centres.count(b); ++t) {
        const Index g = c.centres.offsets[b] + t, r = b * L + t;
        x.row(r) = tok.row(g);
        for (int k = 0; k < 3; ++k) ctr_xyz(r, k) = static_cast<T>(batch.data[c.centres.values[g] * W + k]);
        c.key_padding[static_cast<std::size_t>(r)] = 0;
        c.token_row[static_cast<std::size_t>(g)] = r;
      }
    pos_embedder.forward(ctr_xyz, pos);
    const bool* kp = PaddingT::masked ? reinterpret_cast<const bool*>(c.key_padding.data()) : nullptr;
    MatMap<T> enc = c.encoded.view(B * L, D);
    transformer.forward(x, pos, enc, B, L, nn::AttentionMask{kp, nullptr}, mode, &c.transformer);
    pooling.forward(enc, out.leftCols(D), B, L, kp, &c.pooling);
    if constexpr (StateDim > 0) {
      MatMap<T> st = c.state.view(B, StateDim);
      st = state;
      Out<T> right = out.rightCols(D);
      state_embedder.forward(st, right);
    }
  }
  // backward down to the token gradient (w_dtok_)
  void backward_tokens(In<T> dout, Cache& c) {
    const Eigen::Index B = c.batch, L = c.length, G = c.patches;
    nn::check_shape(dout, B, output_width, "PointPatchEncoder::backward output gradient");
    if constexpr (StateDim > 0) state_embedder.backward(c.state.view(B, StateDim), dout.rightCols(D), nullptr);
    MatMap<T> denc = w_denc_.view(B * L, D), dx = w_dx_.view(B * L, D);
    Out<T> denc_out(denc);
    pooling.backward(c.encoded.view(B * L, D), dout.leftCols(D), c.pooling, &denc_out);
    Out<T> dx_out(dx);
    transformer.backward(denc, c.transformer, &dx_out);
    MatMap<T> dtok = w_dtok_.view(G, D);
    for (Eigen::Index g = 0; g < G; ++g) dtok.row(g) = dx.row(c.token_row[static_cast<std::size_t>(g)]);
  }
  Cache scratch_;
  Workspace<T> w_ctr_, w_denc_, w_dx_, w_dtok_;
};

}  // namespace pprl::encoder
