#pragma once
// The policy slots of the PointPatchRL encoder and the concepts that name what each accepts: a Sampler picks
// patch centres, a Grouper fills each patch, padding decides how the ragged token sequences meet attention
// and pooling.
#include <concepts>
#include <cstdint>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/core/random.hpp"
#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/knn.hpp"

namespace pprl::encoder {

/// A compile-time ratio Num/Den (the FPS sampling ratio).
template <std::intmax_t Num, std::intmax_t Den>
struct Ratio {
  static_assert(Num > 0 && Den > 0 && Num <= Den, "Ratio: must be in (0, 1]");
  static constexpr double value = static_cast<double>(Num) / static_cast<double>(Den);
};

/// First FPS centre: a fixed index (deterministic; 0 as pointnet2's CUDA op) ...
template <Index I = 0>
struct FixedStart {
  static constexpr bool random = false;
  static constexpr Index index = I;
};
/// ... or drawn uniformly from the encoder's seeded generator (the reference's random_start=True).
struct RandomStart {
  static constexpr bool random = true;
  static constexpr Index index = 0;
};

/// Farthest point sampling of ceil(N * ratio) centres per cloud.
template <class R = Ratio<1, 16>, class Start = FixedStart<0>>
struct FarthestPointSampler {
  static constexpr double ratio = R::value;
  /// Centres (global indices) of every cloud of the batch.
  template <int W, class S>
  kernels::RaggedIndices sample(CloudBatchView<W, S> batch, Rng& rng) const {
    kernels::FpsOptions opt;
    opt.ratio = ratio;
    opt.random_start = Start::random;
    opt.start_index = Start::index;
    return kernels::fps_batch(batch, opt, &rng);
  }
  /// The same centres into `out`, whose vectors keep their capacity, with this sampler's scratch: repeated
  /// calls do not allocate (the encoder uses this one).
  template <int W, class S>
  void sample(CloudBatchView<W, S> batch, Rng& rng, kernels::RaggedIndices& out) const {
    kernels::FpsOptions opt;
    opt.ratio = ratio;
    opt.random_start = Start::random;
    opt.start_index = Start::index;
    kernels::fps_batch(batch, opt, &rng, out, workspace_);
  }

 private:
  mutable kernels::FpsWorkspace<float> workspace_;  // scratch only: not part of the sampler's value
};

/// The K nearest neighbours of each centre (the centre included), with a policy for clouds under K points.
template <int K, kernels::ShortCloud Short = kernels::ShortCloud::error>
struct KnnGrouper {
  static constexpr int group_size = K;
  static constexpr kernels::ShortCloud short_cloud = Short;
  /// K global point indices per centre.
  template <int W, class S>
  std::vector<Index> group(CloudBatchView<W, S> batch, const kernels::RaggedIndices& centres) const {
    return kernels::knn_batch<K>(batch, centres, Short);
  }
  /// The same groups into `out`, which keeps its capacity, with this grouper's scratch: repeated calls do not
  /// allocate (the encoder uses this one).
  template <int W, class S>
  void group(CloudBatchView<W, S> batch, const kernels::RaggedIndices& centres, std::vector<Index>& out) const {
    kernels::knn_batch<K>(batch, centres, out, workspace_, Short);
  }

 private:
  mutable kernels::KnnWorkspace<float> workspace_;  // scratch only: not part of the grouper's value
};

/// The reference: padding tokens (and their centres) hold a constant value and take part in attention and
/// pooling (0 for PPRL, -1 for PPRL+Aux).
template <int Value = 0>
struct ReferencePadding {
  static constexpr bool masked = false;
  static constexpr int value = Value;
};
/// Padding tokens are excluded: a key-padding mask in attention, zero weight in the pooling softmax. The
/// embedding of a cloud does not depend on how long the other clouds of its batch are.
struct MaskedPadding {
  static constexpr bool masked = true;
  static constexpr int value = 0;
};

/// What the encoder needs of a sampler. A sampler may also offer sample(batch, rng, out) into a caller's
/// RaggedIndices (and a grouper group(batch, centres, out) into a caller's vector): the encoder then uses those,
/// so that its steady-state passes do not allocate.
template <class S>
concept Sampler = requires(const S& s, CloudBatchView<3, float> b, Rng& rng) {
  { s.sample(b, rng) } -> std::same_as<kernels::RaggedIndices>;
};
/// What the encoder needs of a grouper.
template <class G>
concept Grouper = requires(const G& g, CloudBatchView<3, float> b, const kernels::RaggedIndices& c) {
  { G::group_size } -> std::convertible_to<int>;
  { g.group(b, c) } -> std::same_as<std::vector<Index>>;
};
/// What the encoder needs of a padding policy.
template <class P>
concept Padding = requires {
  { P::masked } -> std::convertible_to<bool>;
  { P::value } -> std::convertible_to<int>;
};

}  // namespace pprl::encoder
