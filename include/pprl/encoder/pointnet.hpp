#pragma once
// The PointNet baseline encoder of the paper's ablation (Qi et al. 2017 without the transform nets): a shared
// MLP applied to every point (xyz, or xyz+rgb when P is 6), a max-pool over each cloud's points, and the
// low-dimensional state projected by one Linear to the same width and concatenated (as PointPatchEncoder does).
// Same interface as PointPatchEncoder: forward(batch, state, out, mode, cache) and backward(dout, cache).
#include <limits>
#include <string>
#include <type_traits>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/nn/mlp.hpp"

namespace pprl::encoder {

/// PointNet over clouds of P features per point: shared MLP P -> Hidden... -> D (ReLU and Norm between layers,
/// plain last layer), per-cloud max-pool, [pool ; Linear(state)] when StateDim > 0.
template <int P, int StateDim, class Norm, int... Widths>
class PointNetEncoder {
 public:
  using T = float;
  using SharedMlp = nn::Mlp<T, Norm, nn::ReLU, P, Widths...>;
  static constexpr int D = SharedMlp::out_features;
  static constexpr int state_dim = StateDim;
  static constexpr int output_width = StateDim > 0 ? 2 * D : D;
  static_assert(P == 3 || P == 6, "PointNetEncoder: P must be 3 (xyz) or 6 (xyz+rgb)");

  SharedMlp mlp;
  nn::Linear<(StateDim > 0 ? StateDim : 1), D, T> state_embedder;

  struct Cache {
    typename SharedMlp::Cache mlp;
    nn::Workspace<T> points, features, state;
    std::vector<Index> argmax;  // [B, D] row of the maximum
    std::vector<Index> offsets;
    Eigen::Index batch = 0, rows = 0;
  };

  PointNetEncoder() = default;
  explicit PointNetEncoder(Rng& init, std::uint64_t = 0) { reset(init); }
  void reset(Rng& init) {
    mlp.reset(init);
    state_embedder.reset(init);
  }

  template <int W, class S>
  void forward(CloudBatchView<W, S> batch, nn::In<T> state, nn::Out<T> out, nn::Mode mode, Cache* cache_in = nullptr) {
    static_assert(P == 3 || W == 6, "PointNetEncoder: P = 6 needs xyz+rgb clouds");
    Cache& c = cache_in ? *cache_in : scratch_;
    validate(batch);
    const Eigen::Index B = batch.size(), N = batch.total_points();
    for (Index b = 0; b < B; ++b)
      require(batch.cloud_size(b) > 0, "PointNetEncoder: cloud ", b, " has no points");
    require<ShapeError>(out.rows() == B && out.cols() == output_width, "PointNetEncoder: output must be [", B, " x ",
                        output_width, "], got [", out.rows(), " x ", out.cols(), "]");
    if constexpr (StateDim > 0)
      require<ShapeError>(state.rows() == B && state.cols() == StateDim, "PointNetEncoder: state must be [", B,
                          " x ", StateDim, "], got [", state.rows(), " x ", state.cols(), "]");
    nn::MatMap<T> pts = c.points.view(N, P);
    for (Index i = 0; i < N; ++i)
      for (int k = 0; k < P; ++k) pts(i, k) = static_cast<T>(batch.data[i * W + k]);
    nn::MatMap<T> feat = c.features.view(N, D);
    mlp.forward(pts, feat, mode, &c.mlp);
    c.batch = B;
    c.rows = N;
    c.offsets.assign(batch.offsets.begin(), batch.offsets.end());
    c.argmax.resize(static_cast<std::size_t>(B * D));
    for (Index b = 0; b < B; ++b) {  // the running maximum of each feature, the cloud's rows in order
      Index* best = c.argmax.data() + b * D;
      T* top = out.data() + b * out.outerStride();
      const T* first = feat.data() + batch.offsets[b] * D;
      for (int d = 0; d < D; ++d) {
        best[d] = batch.offsets[b];
        top[d] = first[d];
      }
      for (Index i = batch.offsets[b] + 1; i < batch.offsets[b + 1]; ++i) {
        const T* row = feat.data() + i * D;
        for (int d = 0; d < D; ++d)
          if (row[d] > top[d]) {  // strictly greater: the first maximum, as torch.max
            top[d] = row[d];
            best[d] = i;
          }
      }
    }
    if constexpr (StateDim > 0) {
      nn::MatMap<T> st = c.state.view(B, StateDim);
      st = state;
      nn::Out<T> right = out.rightCols(D);
      state_embedder.forward(st, right);
    }
  }

  /// The stages of a batch cut into parts that run apart (a sharded SAC update; see PointPatchEncoder): without
  /// normalisation one stage, the forward in training mode. With BatchNorm the shared MLP would need the batch's
  /// statistics between its layers, which this encoder does not offer (sync_points -1: not shardable).
  static constexpr int sync_points = std::is_same_v<Norm, nn::NoNorm> ? 0 : -1;
  template <int W, class S>
  void forward_stage(int stage, CloudBatchView<W, S> batch, nn::In<T> state, nn::Out<T> out, Cache& c,
                     const nn::ChannelMoments*, nn::ChannelMoments*) {
    static_assert(sync_points == 0, "PointNetEncoder: only the encoder without normalisation runs in shards");
    require(stage == 0, "PointNetEncoder::forward_stage: no stage ", stage);
    forward(batch, state, out, nn::Mode::train, &c);
  }
  void backward_stage(int stage, nn::In<T> dout, Cache& c, const nn::ChannelGradSums*, nn::ChannelGradSums*) {
    require(stage == 0, "PointNetEncoder::backward_stage: no stage ", stage);
    backward(dout, c);
  }
  void track_stage(int, const nn::ChannelMoments&) {}

  void backward(nn::In<T> dout, Cache& c) {
    const Eigen::Index B = c.batch, N = c.rows;
    nn::check_shape(dout, B, output_width, "PointNetEncoder::backward output gradient");
    if constexpr (StateDim > 0) state_embedder.backward(c.state.view(B, StateDim), dout.rightCols(D), nullptr);
    nn::MatMap<T> dfeat = w_dfeat_.view(N, D);
    dfeat.setZero();
    for (Index b = 0; b < B; ++b)
      for (int d = 0; d < D; ++d) dfeat(c.argmax[static_cast<std::size_t>(b * D + d)], d) += dout(b, d);
    mlp.backward(c.points.view(N, P), dfeat, c.mlp, nullptr);
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    mlp.for_each_param(f, prefix + "mlp.");
    if constexpr (StateDim > 0) state_embedder.for_each_param(f, prefix + "state_embedder.");
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    mlp.for_each_buffer(f, prefix + "mlp.");
  }
  template <class F>
  void for_each_rng(F&&, const std::string& = "") {}

 private:
  template <int W, class S>
  static void validate(CloudBatchView<W, S> batch) {
    validate_structure(batch);
    for (Index b = 0; b < batch.size(); ++b) validate_values(batch.cloud(b), b);
  }
  Cache scratch_;
  nn::Workspace<T> w_dfeat_;
};

}  // namespace pprl::encoder
