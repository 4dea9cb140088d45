#pragma once
// The observation encoders SAC is composed with, behind one interface (RlEncoder):
//   StateEncoder<S>                 no network: the embedding is the state itself (state-only SAC)
//   CloudEncoder<Net, CloudWidth>   a point-cloud encoder (PointPatchEncoder or PointNetEncoder) over ObsBatch
//   AuxCloudEncoder<AuxNet, W>      the PPRL+Aux encoder: the embedding plus the reconstruction loss, which SAC
//                                   adds to the critic loss
// Each has forward(obs, out, mode, cache), backward(dout, cache), and the visitors for parameters, buffers and
// generators (for the optimiser, Polyak averaging and checkpoints).
#include <concepts>
#include <string>
#include <utility>

#include "pprl/aux/reconstruction.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/encoder/pointnet.hpp"
#include "pprl/nn/module.hpp"
#include "pprl/rl/environment.hpp"

namespace pprl::rl {

/// What SAC needs of an encoder.
template <class E>
concept RlEncoder = nn::StochasticModule<E> && nn::CachedModule<E> &&
                    requires(E e, const ObsBatch<E::cloud_width, E::state_dim>& obs, nn::Mat<typename E::T>& out,
                             typename E::Cache& cache) {
  { E::output_width } -> std::convertible_to<int>;
  { E::has_aux } -> std::convertible_to<bool>;
  e.forward(obs, nn::Out<typename E::T>(out), nn::Mode::train, &cache);
  e.backward(nn::In<typename E::T>(out), cache);
};

/// How many BatchNorm synchronisation points an encoder's forward has when a batch is cut into shards
/// (Sac's SacConfig::shards): E::sync_points where it says, else -1 (it cannot run in shards).
template <class E>
inline constexpr int sync_points_v = -1;
template <class E>
  requires requires { E::sync_points; }
inline constexpr int sync_points_v<E> = E::sync_points;

/// Whether a network's embedding of a cloud depends on the longest sequence of its batch (PointPatchEncoder with
/// padding that is not masked): E::pads_to_batch where it says, else false.
template <class E>
inline constexpr bool pads_to_batch_v = false;
template <class E>
  requires requires { E::pads_to_batch; }
inline constexpr bool pads_to_batch_v<E> = E::pads_to_batch;

/// The cache type of an encoder's reconstruction loss (None for encoders without one).
template <class E>
struct AuxCacheOf {
  using type = None;
};
template <class E>
  requires requires { typename E::AuxCache; }
struct AuxCacheOf<E> {
  using type = typename E::AuxCache;
};

/// The identity on the state: SAC on low-dimensional observations.
template <int StateDim, class Scalar = float>
struct StateEncoder {
  using T = Scalar;
  static constexpr int cloud_width = 0, state_dim = StateDim, output_width = StateDim;
  static constexpr bool has_aux = false;
  static_assert(StateDim > 0, "StateEncoder: needs a state");
  struct Cache {};
  StateEncoder() = default;
  explicit StateEncoder(Rng&, std::uint64_t = 0) {}
  void forward(const ObsBatch<0, StateDim>& obs, nn::Out<T> out, nn::Mode, Cache* = nullptr) {
    nn::check_shape(out, obs.size(), StateDim, "StateEncoder::forward output");
    out = obs.state_rows().template cast<T>();
  }
  void backward(nn::In<T>, Cache&) {}
  static constexpr int sync_points = 0;  // the stages of a sharded update (see CloudEncoder): one, the forward
  void forward_stage(int, const ObsBatch<0, StateDim>& obs, nn::Out<T> out, Cache& c, const nn::ChannelMoments*,
                     nn::ChannelMoments*) {
    forward(obs, out, nn::Mode::train, &c);
  }
  void backward_stage(int, nn::In<T>, Cache&, const nn::ChannelGradSums*, nn::ChannelGradSums*) {}
  void track_stage(int, const nn::ChannelMoments&) {}
  template <class F>
  void for_each_param(F&&, const std::string& = "") {}
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}
  template <class F>
  void for_each_rng(F&&, const std::string& = "") {}
};

/// Holds a network and forwards the visitors of its parameters, buffers and generators to it.
template <class NetT>
struct WrapsNet {
  NetT net;
  WrapsNet() = default;
  template <class... Args>
  explicit WrapsNet(Args&&... args) : net(std::forward<Args>(args)...) {}
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    net.for_each_param(f, prefix);
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    net.for_each_buffer(f, prefix);
  }
  template <class F>
  void for_each_rng(F&& f, const std::string& prefix = "") {
    net.for_each_rng(f, prefix);
  }
};

/// A point-cloud encoder over observations of CloudWidth values per point.
template <class Net, int CloudWidth>
struct CloudEncoder : WrapsNet<Net> {
  using WrapsNet<Net>::net;
  using T = typename Net::T;
  static constexpr int cloud_width = CloudWidth, state_dim = Net::state_dim, output_width = Net::output_width;
  static constexpr bool has_aux = false;
  using Cache = typename Net::Cache;

  CloudEncoder() = default;
  explicit CloudEncoder(Rng& init, std::uint64_t seed = 0) : WrapsNet<Net>(init, seed) {}
  void forward(const ObsBatch<CloudWidth, state_dim>& obs, nn::Out<T> out, nn::Mode mode, Cache* cache = nullptr) {
    net.forward(obs.clouds.view(), obs.state_rows(), out, mode, cache);
  }
  void backward(nn::In<T> dout, Cache& cache) { net.backward(dout, cache); }
  /// A batch cut into parts (shards) that run apart, each on its own copy of the encoder: the forward and the
  /// backward in sync_points + 1 stages, between which the caller combines the parts' BatchNorm statistics
  /// (nn::ChannelMoments, nn::ChannelGradSums) in a fixed order; track_stage() moves the running statistics
  /// of the module that keeps them. sync_points -1: this network cannot be cut.
  static constexpr int sync_points = Net::sync_points;
  /// Whether a cloud's embedding depends on the longest sequence of its batch (padding that is not masked): then
  /// the last stage takes that length (see PointPatchEncoder::forward_stage) and longest() reads a part's.
  static constexpr bool pads_to_batch = pads_to_batch_v<Net>;
  void forward_stage(int stage, const ObsBatch<CloudWidth, state_dim>& obs, nn::Out<T> out, Cache& cache,
                     const nn::ChannelMoments* batch, nn::ChannelMoments* part, Eigen::Index length = 0) {
    if constexpr (pads_to_batch)
      net.forward_stage(stage, obs.clouds.view(), obs.state_rows(), out, cache, batch, part, length);
    else
      net.forward_stage(stage, obs.clouds.view(), obs.state_rows(), out, cache, batch, part);
  }
  static Eigen::Index longest(const Cache& cache) {
    if constexpr (pads_to_batch) return Net::longest(cache);
    else return 0;
  }
  void backward_stage(int stage, nn::In<T> dout, Cache& cache, const nn::ChannelGradSums* batch,
                      nn::ChannelGradSums* part) {
    net.backward_stage(stage, dout, cache, batch, part);
  }
  void track_stage(int stage, const nn::ChannelMoments& batch) { net.track_stage(stage, batch); }
  /// Synchronised BatchNorm over the ranks of `world` in training-mode forward()/backward() (null: off).
  void set_batch_sync(Collective* world) {
    if constexpr (requires { net.set_batch_sync(world); }) net.set_batch_sync(world);
  }
};

/// The PPRL+Aux encoder: the embedding as CloudEncoder, plus aux_forward / aux_backward for the reconstruction
/// loss (the reference's 0.5 Chamfer + 0.1 colour), which SAC adds to the critic loss.
template <class AuxNet, int CloudWidth>
struct AuxCloudEncoder : WrapsNet<AuxNet> {
  using WrapsNet<AuxNet>::net;
  using Net = typename AuxNet::Encoder;
  using T = typename Net::T;
  static constexpr int cloud_width = CloudWidth, state_dim = Net::state_dim, output_width = Net::output_width;
  static constexpr bool has_aux = true;
  using Cache = typename Net::Cache;
  using AuxCache = typename AuxNet::Reconstruction::Cache;

  AuxCloudEncoder() = default;
  explicit AuxCloudEncoder(Rng& init, std::uint64_t seed = 0, double dropout = 0.1)
      : WrapsNet<AuxNet>(init, seed, dropout) {}
  void forward(const ObsBatch<CloudWidth, state_dim>& obs, nn::Out<T> out, nn::Mode mode, Cache* cache = nullptr) {
    net.encoder.forward(obs.clouds.view(), obs.state_rows(), out, mode, cache);
  }
  void backward(nn::In<T> dout, Cache& cache) { net.encoder.backward(dout, cache); }
  /// The embedding's stages in shards, as CloudEncoder's; the reconstruction loss's are aux_prepare_part,
  /// aux_forward_stage and aux_backward_stage.
  static constexpr int sync_points = Net::sync_points;
  static constexpr bool pads_to_batch = pads_to_batch_v<Net>;  ///< as CloudEncoder's
  void forward_stage(int stage, const ObsBatch<CloudWidth, state_dim>& obs, nn::Out<T> out, Cache& cache,
                     const nn::ChannelMoments* batch, nn::ChannelMoments* part, Eigen::Index length = 0) {
    if constexpr (pads_to_batch)
      net.encoder.forward_stage(stage, obs.clouds.view(), obs.state_rows(), out, cache, batch, part, length);
    else
      net.encoder.forward_stage(stage, obs.clouds.view(), obs.state_rows(), out, cache, batch, part);
  }
  static Eigen::Index longest(const Cache& cache) {
    if constexpr (pads_to_batch) return Net::longest(cache);
    else return 0;
  }
  void backward_stage(int stage, nn::In<T> dout, Cache& cache, const nn::ChannelGradSums* batch,
                      nn::ChannelGradSums* part) {
    net.encoder.backward_stage(stage, dout, cache, batch, part);
  }
  void track_stage(int stage, const nn::ChannelMoments& batch) { net.encoder.track_stage(stage, batch); }
  /// Synchronised BatchNorm over the ranks of `world` in training-mode whole-batch passes (forward(), aux_forward()
  /// and their backwards, called by every rank together); the sharded passes of an update over ranks combine
  /// their statistics between the stages instead.
  void set_batch_sync(Collective* world) {
    if constexpr (requires { net.encoder.set_batch_sync(world); }) net.encoder.set_batch_sync(world);
  }
  /// The reconstruction loss of the batch's clouds (its own patching, as the reference).
  double aux_forward(const ObsBatch<CloudWidth, state_dim>& obs, nn::Mode mode, AuxCache& cache) {
    return static_cast<double>(net.aux.forward(net.encoder, obs.clouds.view(), mode, cache).total);
  }
  void aux_backward(AuxCache& cache, T scale = T(1)) { net.aux.backward(net.encoder, cache, scale); }
  /// The reconstruction loss of one part of a batch cut into parts (MaskedReconstruction::forward_stage): the
  /// part's patches, whose longest sequence this returns; then the stages, the last padding every sequence to
  /// `length` (the longest over the parts) and returning the part's loss.
  Eigen::Index aux_prepare_part(const ObsBatch<CloudWidth, state_dim>& obs, AuxCache& cache) {
    return net.aux.prepare_part(net.encoder, obs.clouds.view(), cache);
  }
  double aux_forward_stage(int stage, const ObsBatch<CloudWidth, state_dim>& obs, AuxCache& cache,
                           const nn::ChannelMoments* batch, nn::ChannelMoments* part, Eigen::Index length) {
    return static_cast<double>(
        net.aux.forward_stage(stage, net.encoder, obs.clouds.view(), cache, batch, part, length).total);
  }
  void aux_backward_stage(int stage, AuxCache& cache, T scale, const nn::ChannelGradSums* batch,
                          nn::ChannelGradSums* part) {
    net.aux.backward_stage(stage, net.encoder, cache, scale, batch, part);
  }
};

}  // namespace pprl::rl
