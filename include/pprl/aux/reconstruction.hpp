#pragma once
// PPRL+Aux: PointGPT-style masked autoregressive reconstruction of the patches as an auxiliary loss on the
// shared tokenizer and transformer of a PointPatchEncoder (Gyenes et al., CoRL 2024, sec. 3.2;
// docs/reference.md section 5).
//
//   patches (own FPS/kNN call) -> tokenizer -> Morton order per cloud (descending code, padding last)
//   encoder input  [SOS, x_0 .. x_{G-2}], positions [SOS_pos, PE(c_0) .. PE(c_{G-2})]  (SOS = SOS_pos = 1.0)
//   the encoder's shared blocks (causal + random masks, key padding) -> LayerNorm        (gpt_encoder.norm)
//   decoder blocks (same masks), PE of [c_0, unit(c_1 - c_0), ..] added before each -> LayerNorm -> LayerNorm
//   head Linear(D -> K*P): position t predicts patch t (xyz relative to its centre, and rgb)
//   loss policy (default: 0.5 Chamfer + 0.1 colour) over all positions, padding zeroed
//
// backward() accumulates into the encoder's tokenizer and transformer and into this module's own parameters,
// so a training step adds it to the RL loss's gradient.
#include <cmath>
#include <limits>
#include <span>
#include <string>
#include <utility>
#include <vector>

#include "pprl/aux/loss.hpp"
#include "pprl/aux/masks.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/kernels/morton.hpp"

namespace pprl::aux {

using nn::In;
using nn::Mat;
using nn::MatMap;
using nn::Mode;
using nn::Out;
using nn::Workspace;

/// The reconstruction branch for the encoder type EncoderT: DecoderDepth decoder blocks like the encoder's,
/// the two output norms, the prediction head and the loss policy.
template <class EncoderT, int DecoderDepth = 3,
          class LossT = ChamferColourLoss<EncoderT::K, EncoderT::P, typename EncoderT::T>>
class MaskedReconstruction {
 public:
  using T = typename EncoderT::T;
  static constexpr int D = EncoderT::D;
  static constexpr int K = EncoderT::K;
  static constexpr int P = EncoderT::P;
  using Decoder = typename EncoderT::TransformerType::template with_depth<DecoderDepth>;
  using EncoderBlocks = typename EncoderT::TransformerType;
  static_assert(LossT::group_size == K && LossT::point_features == P,
                "MaskedReconstruction: the loss must compare patches of the encoder's K points of P features");
  static constexpr T start_value = T(1);  ///< the constant start token and start position
  static constexpr T pad_value = T(-1);   ///< padding tokens and centres (the reference's GPTTokenizer)

  nn::LayerNorm<D, T> encoder_norm;  ///< gpt_encoder.norm
  Decoder decoder;                   ///< gpt_decoder.transformer_decoder.blocks.*
  nn::LayerNorm<D, T> decoder_norm;  ///< gpt_decoder.transformer_decoder.norm
  nn::LayerNorm<D, T> output_norm;   ///< gpt_decoder.norm
  nn::Linear<D, K * P, T> head;      ///< prediction_head (the reference's Conv1d with kernel 1)
  LossT loss;
  MaskOptions masking;
  Rng rng{0};  ///< draws the random masks

  /// What backward needs, and what the forward computed (for inspection).
  struct Cache {
    kernels::RaggedIndices centres;
    std::vector<Index> groups;
    std::vector<Index> counts;  ///< patches per cloud
    std::vector<Index> slot;    ///< [B*L]: the global patch at each sequence position (-1: padding)
    GptMasks masks;
    typename EncoderT::Tokenizer::Cache tokenizer;
    typename EncoderBlocks::Cache encoder;
    typename Decoder::Cache decoder;
    typename nn::LayerNorm<D, T>::Cache ln_enc, ln_dec, ln_out;
    Workspace<T> points, tokens, x, pos, ctr, encoded, normed, dpe, decoded, z1, z2, pred, target, dpred;
    Eigen::Index batch = 0, length = 0, patches = 0;
    LossValue value;
  };

  MaskedReconstruction() = default;
  /// The reference's initialisation: trunc_normal(0.02) for the nn.Linear layers (the attention
  /// out-projections and the head), PyG's default for the block MLPs, PyTorch's MHA in-projection; LNs (1, 0).
  explicit MaskedReconstruction(Rng& init, std::uint64_t mask_seed = 0) : rng(mask_seed) { reset(init); }
  void reset(Rng& init) {
    decoder.reset(init);
    for (auto& b : decoder.blocks) b.attn.out_proj.reset(init, nn::Init::trunc_normal);
    head.reset(init, nn::Init::trunc_normal);
  }
  /// Attention-probability and MLP dropout of the decoder blocks (the reference uses 0.1 for both).
  void set_dropout(double attn_p, double mlp_p, std::uint64_t seed) { decoder.set_dropout(attn_p, mlp_p, seed); }

  /// Patches and tokenises the batch with the encoder's sampler, grouper and tokenizer, runs the masked
  /// reconstruction and returns the loss. random_mask ([B, L] values, L the largest patch count, true = masked)
  /// replays recorded random masks; empty draws them from rng. A mask that does not fit the batch is an error
  /// raised before anything changes (the encoder's FPS generator is restored, no BatchNorm statistics move).
  template <int W, class S>
  LossValue forward(EncoderT& enc, CloudBatchView<W, S> batch, Mode mode, Cache& c,
                    std::span<const bool> random_mask = {}) {
    const Rng fps_state = enc.rng;
    const Index L = patch(enc, batch, c);
    const Eigen::Index N = c.batch * L;
    try {
      if (!random_mask.empty()) {
        if (static_cast<Eigen::Index>(random_mask.size()) != N)
          throw ShapeError(pprl::detail::cat("MaskedReconstruction: the random mask has ", random_mask.size(),
                                             " values; this batch needs ", c.batch, " x ", L, " = ", N));
        c.masks.build_from(c.counts, L, random_mask.data(), masking);
      } else {
        c.masks.build(c.counts, L, rng, masking);
      }
    } catch (...) {
      enc.rng = fps_state;
      throw;
    }
    enc.tokenizer.forward(c.points.view(c.patches * K, P), c.tokens.view(c.patches, D), K, mode, &c.tokenizer);
    return reconstruct(enc, batch, mode, c);
  }

  /// The forward of one part of a batch cut into parts that run apart (a sharded SAC update; training mode),
  /// whose tokenizer BatchNorms normalise with the whole batch's statistics: first prepare_part(), which patches
  /// the part and returns its longest sequence (its most patches in one cloud); then sync_points + 1 stages as
  /// PointPatchEncoder::forward_stage (stage k < sync_points writes the part's moments, stage k > 0 reads the
  /// batch's), the last of which draws the masks, pads every sequence to `length` (the longest over all the
  /// parts) and returns the part's loss, the mean over its parts' B_part * length positions. The losses of the
  /// parts weighted by B_part / B sum to the loss of the whole batch (the same positions, the same padding).
  /// The running statistics are left to track_stage() on the encoder that keeps them.
  static constexpr int sync_points = EncoderT::sync_points;
  template <int W, class S>
  Eigen::Index prepare_part(EncoderT& enc, CloudBatchView<W, S> batch, Cache& c) {
    return patch(enc, batch, c);
  }
  template <int W, class S>
  LossValue forward_stage(int stage, EncoderT& enc, CloudBatchView<W, S> batch, Cache& c,
                          const nn::ChannelMoments* batch_stats, nn::ChannelMoments* part, Eigen::Index length) {
    if (stage == sync_points)
      require(length >= c.length, "MaskedReconstruction::forward_stage: length ", length,
              " is shorter than this part's longest sequence, ", c.length);
    enc.tokenizer.forward_stage(stage, c.points.view(c.patches * K, P), c.tokens.view(c.patches, D), K, c.tokenizer,
                                batch_stats, part);
    if (stage < sync_points) return {};
    c.length = length;
    c.masks.build(c.counts, length, rng, masking);
    return reconstruct(enc, batch, Mode::train, c);
  }

  /// Accumulates scale * d loss / d parameter into this module and the encoder's tokenizer and transformer.
  void backward(EncoderT& enc, Cache& c, T scale = T(1)) {
    backward_tokens(enc, c, scale);
    enc.tokenizer.backward(c.points.view(c.patches * K, P), w_dtok_.view(c.patches, D), c.tokenizer);
  }
  /// backward() of one part (see forward_stage): stage 0 starts from the loss (scaled by `scale`: the part's
  /// weight times the loss's), the tokenizer's BatchNorms take the batch's gradient sums between the stages.
  void backward_stage(int stage, EncoderT& enc, Cache& c, T scale, const nn::ChannelGradSums* batch_sums,
                      nn::ChannelGradSums* part) {
    if (stage == 0) backward_tokens(enc, c, scale);
    enc.tokenizer.backward_stage(stage, c.points.view(c.patches * K, P), w_dtok_.view(c.patches, D), c.tokenizer,
                                 batch_sums, part);
  }

  /// The names this library gives the branch's parameters (modelled on the reference's module names, not checked
/// against a reference checkpoint): gpt_encoder.norm.*,
  /// gpt_decoder.transformer_decoder.blocks.i.*, gpt_decoder.transformer_decoder.norm.*, gpt_decoder.norm.*,
  /// prediction_head.* (weight [K*P, D]).
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    encoder_norm.for_each_param(f, prefix + "gpt_encoder.norm.");
    decoder.for_each_param(f, prefix + "gpt_decoder.transformer_decoder.");
    decoder_norm.for_each_param(f, prefix + "gpt_decoder.transformer_decoder.norm.");
    output_norm.for_each_param(f, prefix + "gpt_decoder.norm.");
    head.for_each_param(f, prefix + "prediction_head.");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  /// Visits the mask generator and the decoder's dropout generators.
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    f(prefix + "gpt_encoder.mask_rng", rng);
    decoder.for_each_rng(f, prefix + "gpt_decoder.transformer_decoder.");
  }

 private:
  // patches the batch with the encoder's sampler and grouper (its FPS generator); returns the longest sequence
  template <int W, class S>
  Eigen::Index patch(EncoderT& enc, CloudBatchView<W, S> batch, Cache& c) {
    const Index B = batch.size();
    require(B > 0, "MaskedReconstruction: the batch has no clouds");
    const Eigen::Index G = enc.make_patches(batch, c.centres, c.groups, c.points);
    c.counts.resize(static_cast<std::size_t>(B));
    Index L = 0;
    for (Index b = 0; b < B; ++b) L = std::max(L, c.counts[b] = c.centres.count(b));
    c.batch = B;
    c.length = L;
    c.patches = G;
    return L;
  }

  // from the tokens and the masks to the loss: Morton order, the shifted encoder input, the shared blocks, the
  // decoder, the head, and the loss with its gradient in the prediction
  template <int W, class S>
  LossValue reconstruct(EncoderT& enc, CloudBatchView<W, S> batch, Mode mode, Cache& c) {
    const Index B = c.batch, L = c.length;
    const Eigen::Index N = B * L, G = c.patches;
    const MatMap<T> pts = c.points.view(G * K, P), tok = c.tokens.view(G, D);
    // Morton order per cloud; padded centres and targets
    c.slot.assign(static_cast<std::size_t>(N), Index(-1));
    MatMap<T> ctr = c.ctr.view(N, 3), target = c.target.view(N, K * P);
    ctr.setConstant(pad_value);
    target.setZero();
    std::vector<float>& xyz = w_xyz_;
    for (Index b = 0; b < B; ++b) {
      const Index n = c.counts[b], off = c.centres.offsets[b];
      xyz.resize(static_cast<std::size_t>(3 * n));
      for (Index t = 0; t < n; ++t)
        for (int k = 0; k < 3; ++k) xyz[3 * t + k] = static_cast<float>(batch.data[c.centres.values[off + t] * W + k]);
      std::vector<Index>& order = w_order_;
      kernels::morton_order(xyz.data(), n, w_morton_keys_, order);
      for (Index t = 0; t < n; ++t) {
        const Index g = off + order[t], r = b * L + t;
        c.slot[r] = g;
        for (int k = 0; k < 3; ++k) ctr(r, k) = static_cast<T>(batch.data[c.centres.values[g] * W + k]);
        target.row(r) = Eigen::Map<const Eigen::Matrix<T, 1, K * P>>(pts.data() + g * K * P);
      }
    }

    // encoder input: the start token, then the sequence shifted by one (the last token dropped)
    MatMap<T> x = c.x.view(N, D), pos = c.pos.view(N, D), pe = w_pe_.view(N, D);
    enc.pos_embedder.forward(ctr, pe);
    for (Index b = 0; b < B; ++b) {
      x.row(b * L).setConstant(start_value);
      pos.row(b * L).setConstant(start_value);
      for (Index t = 1; t < L; ++t) {
        const Index r = b * L + t, g = c.slot[r - 1];
        if (g >= 0)
          x.row(r) = tok.row(g);
        else
          x.row(r).setConstant(pad_value);
        pos.row(r) = pe.row(r - 1);
      }
    }
    const nn::AttentionMask mask = c.masks.view();
    MatMap<T> enc_out = c.encoded.view(N, D), h = c.normed.view(N, D);
    enc.transformer.forward(x, pos, enc_out, B, L, mask, mode, &c.encoder);
    encoder_norm.forward(enc_out, h, &c.ln_enc);

    // decoder positions: the first centre absolute, then the unit directions between consecutive centres
    MatMap<T> dirs = w_dirs_.view(N, 3), dpe = c.dpe.view(N, D);
    for (Index b = 0; b < B; ++b) {
      dirs.row(b * L) = ctr.row(b * L);
      for (Index t = 1; t < L; ++t) {
        const Index r = b * L + t;
        const Eigen::Matrix<T, 1, 3> d = ctr.row(r) - ctr.row(r - 1);
        const T len = std::sqrt(d.squaredNorm());
        for (int k = 0; k < 3; ++k) dirs(r, k) = nan_to_num(d[k] / len);
      }
    }
    enc.pos_embedder.forward(dirs, dpe);
    MatMap<T> dec = c.decoded.view(N, D), z1 = c.z1.view(N, D), z2 = c.z2.view(N, D);
    decoder.forward(h, dpe, dec, B, L, mask, mode, &c.decoder);
    decoder_norm.forward(dec, z1, &c.ln_dec);
    output_norm.forward(z1, z2, &c.ln_out);
    MatMap<T> pred = c.pred.view(N, K * P), dpred = c.dpred.view(N, K * P);
    head.forward(z2, pred);
    c.value = loss.forward_backward(pred, target, c.masks.key_padding(), dpred);
    return c.value;
  }


  // the loss's gradient (times scale) back to the tokens, into w_dtok_ (the tokenizer's backward is the caller's)
  void backward_tokens(EncoderT& enc, Cache& c, T scale) {
    const Eigen::Index N = c.batch * c.length, G = c.patches;
    MatMap<T> dpred = w_dpred_.view(N, K * P);
    dpred = c.dpred.view(N, K * P) * scale;
    MatMap<T> d1 = w_d1_.view(N, D), d2 = w_d2_.view(N, D);
    Out<T> d1o(d1), d2o(d2);
    head.backward(c.z2.view(N, D), dpred, &d1o);                    // d1 = d z2
    output_norm.backward(c.z1.view(N, D), d1, c.ln_out, &d2o);      // d2 = d z1
    decoder_norm.backward(c.decoded.view(N, D), d2, c.ln_dec, &d1o);  // d1 = d decoded
    decoder.backward(d1, c.decoder, &d2o);                           // d2 = d normed
    encoder_norm.backward(c.encoded.view(N, D), d2, c.ln_enc, &d1o);  // d1 = d encoded
    enc.transformer.backward(d1, c.encoder, &d2o);                   // d2 = d x
    MatMap<T> dtok = w_dtok_.view(G, D);
    dtok.setZero();
    for (Eigen::Index b = 0; b < c.batch; ++b)
      for (Eigen::Index t = 1; t < c.length; ++t) {
        const Index g = c.slot[b * c.length + t - 1];
        if (g >= 0) dtok.row(g) += d2.row(b * c.length + t);
      }
  }

  // torch.nan_to_num: NaN (0/0 for repeated centres and padding) -> 0, +-inf -> the largest finite values
  static T nan_to_num(T v) {
    if (std::isnan(v)) return T(0);
    if (std::isinf(v)) return v > 0 ? std::numeric_limits<T>::max() : std::numeric_limits<T>::lowest();
    return v;
  }
  std::vector<float> w_xyz_;
  std::vector<std::pair<std::uint64_t, Index>> w_morton_keys_;  // the Morton sort's scratch
  std::vector<Index> w_order_;
  Workspace<T> w_pe_, w_dirs_, w_dpred_, w_d1_, w_d2_, w_dtok_;
};

/// The PPRL+Aux encoder: a PointPatchEncoder (its embedding for the RL heads) and the reconstruction branch
/// sharing its tokenizer and transformer. The reference's setting pads with -1 (ReferencePadding<-1>) and uses
/// dropout 0.1 in the attention probabilities and the MLPs of every block, encoder and decoder.
template <class EncoderT, int DecoderDepth = 3,
          class LossT = ChamferColourLoss<EncoderT::K, EncoderT::P, typename EncoderT::T>>
struct AuxPointPatchEncoder {
  using Encoder = EncoderT;
  using Reconstruction = MaskedReconstruction<EncoderT, DecoderDepth, LossT>;
  using T = typename EncoderT::T;
  static constexpr int output_width = EncoderT::output_width;
  EncoderT encoder;
  Reconstruction aux;

  AuxPointPatchEncoder() = default;
  /// Initialises both as the reference and sets the dropout of every block (0.1 in the reference).
  explicit AuxPointPatchEncoder(Rng& init, std::uint64_t seed = 0, double dropout = 0.1)
      : encoder(init, seed), aux(init, seed + 1) {
    encoder.transformer.set_dropout(dropout, dropout, seed + 2);
    aux.set_dropout(dropout, dropout, seed + 2 + 2 * EncoderT::TransformerType::depth);
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    encoder.for_each_param(f, prefix);
    aux.for_each_param(f, prefix);
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    encoder.for_each_buffer(f, prefix);
  }
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    encoder.for_each_rng(f, prefix);
    aux.for_each_rng(f, prefix);
  }
};

}  // namespace pprl::aux
