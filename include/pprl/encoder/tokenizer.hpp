#pragma once
// The mini-PointNet patch tokenizer of PointPatchRL (Gyenes et al., CoRL 2024, sec. 3.1), as the reference
// builds it from PyG MLPs: mlp_1 = Linear(P->128), BatchNorm, ReLU, Linear(128->256); a max over the patch's
// points; [patch max ; point feature] (512); mlp_2 = Linear(512->512), BatchNorm, ReLU, Linear(512->Dout); a
// max over the patch. The first Linear of mlp_2 is split exactly: W [max ; f] = W_max max + W_pt f, and the
// first term is computed once per patch instead of once per point (a quarter of the tokenizer's work).
#include <string>

#include "pprl/nn/activation.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/norm.hpp"
#include "pprl/nn/pooling.hpp"

namespace pprl::encoder {

using nn::In;
using nn::Mat;
using nn::MatMap;
using nn::Mode;
using nn::Out;
using nn::Workspace;

/// Mini-PointNet from P point features (3: xyz relative to the centre; 6: plus the point's rgb) to Dout. The
/// hidden widths H1, H2, H3 are the reference's 128, 256, 512 unless a smaller configuration asks for others.
template <int P, int Dout, class T = float, int H1 = 128, int H2 = 256, int H3 = 512>
struct MiniPointNet {
  static_assert(P == 3 || P == 6, "MiniPointNet: a patch point has 3 (xyz) or 6 (xyz+rgb) features");
  static constexpr int point_features = P;
  static constexpr int token_width = Dout;
  static constexpr int h1 = H1, h2 = H2, h3 = H3;
  using scalar_type = T;

  nn::Linear<P, h1, T> lin1;
  nn::BatchNorm<h1, T> bn1;
  nn::Linear<h1, h2, T> lin2;
  nn::Linear<2 * h2, h3, T> lin3;  // columns [0, 256) act on the patch max, [256, 512) on the point feature
  nn::BatchNorm<h3, T> bn3;
  nn::Linear<h3, Dout, T> lin4;

  /// Activations for backward.
  struct Cache {
    typename nn::BatchNorm<h1, T>::Cache bn1;
    typename nn::BatchNorm<h3, T>::Cache bn3;
    typename nn::MaxPoolGroups<T>::Cache pool1, pool2;
    Workspace<T> z1, a1, f, m, z3, a3, z4;
    Eigen::Index rows = 0, groups = 0, group_size = 0;
  };

  MiniPointNet() = default;
  /// Synchronised BatchNorms over the ranks of `world` in training-mode forward() and backward() (null: off).
  void set_batch_sync(Collective* world) {
    bn1.sync = world;
    bn3.sync = world;
  }
  /// PyG Linear's default (kaiming-uniform) initialisation, as the reference keeps it.
  explicit MiniPointNet(Rng& rng) { reset(rng); }
  void reset(Rng& rng) {
    lin1.reset(rng);
    lin2.reset(rng);
    lin3.reset(rng);
    lin4.reset(rng);
  }

  /// points: [groups*group_size, P] (patch-major) -> tokens: [groups, Dout].
  void forward(In<T> points, Out<T> tokens, Eigen::Index group_size, Mode mode, Cache* cache_in = nullptr) {
    Cache& c = cache_in ? *cache_in : scratch_;
    first_linear(points, group_size, c);
    nn::check_shape(tokens, c.groups, Dout, "MiniPointNet::forward output");
    bn1.forward(c.z1.view(c.rows, h1), c.a1.view(c.rows, h1), mode, &c.bn1);
    middle(c);
    bn3.forward(c.z3.view(c.rows, h3), c.a3.view(c.rows, h3), mode, &c.bn3);
    last(tokens, c);
  }

  /// The forward of one part of a batch cut into parts that run apart, whose BatchNorms normalise with the
  /// whole batch's statistics (pprl::nn::ChannelMoments): three stages, with the parts' moments combined between
  /// them. Stage 0 writes the moments of bn1's input, stage 1 normalises with the batch's (`batch`) and writes
  /// those of bn3's input, stage 2 normalises with the batch's and writes the tokens. Training mode; the
  /// running statistics are left to track_stage() on the module that keeps them.
  static constexpr int sync_points = 2;
  void forward_stage(int stage, In<T> points, Out<T> tokens, Eigen::Index group_size, Cache& c,
                     const nn::ChannelMoments* batch, nn::ChannelMoments* part) {
    switch (stage) {
      case 0:
        first_linear(points, group_size, c);
        bn1.moments(c.z1.view(c.rows, h1), *part);
        return;
      case 1:
        bn1.forward_with(c.z1.view(c.rows, h1), c.a1.view(c.rows, h1), *batch, &c.bn1);
        middle(c);
        bn3.moments(c.z3.view(c.rows, h3), *part);
        return;
      case 2:
        bn3.forward_with(c.z3.view(c.rows, h3), c.a3.view(c.rows, h3), *batch, &c.bn3);
        last(tokens, c);
        return;
      default:
        throw InvalidArgument(pprl::detail::cat("MiniPointNet::forward_stage: no stage ", stage));
    }
  }
  /// The running statistics of the BatchNorm that ends forward stage `stage` (0: bn1, 1: bn3), from the batch's.
  void track_stage(int stage, const nn::ChannelMoments& batch) {
    if (stage == 0)
      bn1.track(batch);
    else
      bn3.track(batch);
  }

  /// Accumulates every parameter gradient from the token gradient (the points need none). `points` is the
  /// forward input.
  void backward(In<T> points, In<T> dtokens, Cache& c) {
    backward_last(dtokens, c);
    const Eigen::Index R = c.rows;
    MatMap<T> da3 = w_da3_.view(R, h3), dz3 = w_dz3_.view(R, h3), da1 = w_da1_.view(R, h1), dz1 = w_dz1_.view(R, h1);
    Out<T> dz3_out(dz3);
    bn3.backward(c.z3.view(R, h3), da3, c.bn3, &dz3_out);
    backward_middle(c);
    Out<T> dz1_out(dz1);
    bn1.backward(c.z1.view(R, h1), da1, c.bn1, &dz1_out);
    lin1.backward(points, dz1, nullptr);
  }
  /// backward() of one part of a batch cut into parts (see forward_stage): stage 0 writes the gradient sums of
  /// bn3, stage 1 takes the batch's and writes those of bn1, stage 2 takes the batch's and ends at lin1.
  void backward_stage(int stage, In<T> points, In<T> dtokens, Cache& c, const nn::ChannelGradSums* batch,
                      nn::ChannelGradSums* part) {
    const Eigen::Index R = c.rows;
    MatMap<T> da3 = w_da3_.view(R, h3), dz3 = w_dz3_.view(R, h3), da1 = w_da1_.view(R, h1), dz1 = w_dz1_.view(R, h1);
    switch (stage) {
      case 0:
        backward_last(dtokens, c);
        bn3.grad_sums(c.z3.view(R, h3), da3, c.bn3, *part);
        return;
      case 1:
        bn3.backward_with(c.z3.view(R, h3), da3, c.bn3, *batch, dz3);
        backward_middle(c);
        bn1.grad_sums(c.z1.view(R, h1), da1, c.bn1, *part);
        return;
      case 2:
        bn1.backward_with(c.z1.view(R, h1), da1, c.bn1, *batch, dz1);
        lin1.backward(points, dz1, nullptr);
        return;
      default:
        throw InvalidArgument(pprl::detail::cat("MiniPointNet::backward_stage: no stage ", stage));
    }
  }

  /// The reference's names: mlp_1.lins.0, mlp_1.norms.0, mlp_1.lins.1, mlp_2.lins.0, mlp_2.norms.0, mlp_2.lins.1.
  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    lin1.for_each_param(f, prefix + "mlp_1.lins.0.");
    bn1.for_each_param(f, prefix + "mlp_1.norms.0.");
    lin2.for_each_param(f, prefix + "mlp_1.lins.1.");
    lin3.for_each_param(f, prefix + "mlp_2.lins.0.");
    bn3.for_each_param(f, prefix + "mlp_2.norms.0.");
    lin4.for_each_param(f, prefix + "mlp_2.lins.1.");
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    bn1.for_each_buffer(f, prefix + "mlp_1.norms.0.");
    bn3.for_each_buffer(f, prefix + "mlp_2.norms.0.");
  }

  /// Multiply-accumulates per point (with the patch term of lin3 counted once per patch of K points).
  static constexpr double macs_per_point(int K) {
    return double(P) * h1 + double(h1) * h2 + double(h2) * h3 + double(h2) * h3 / K + double(h3) * Dout;
  }

 private:
  // forward up to bn1: checks, the cache's sizes, z1 = lin1(points)
  void first_linear(In<T> points, Eigen::Index group_size, Cache& c) {
    nn::check_cols(points, P, "MiniPointNet::forward input");
    require(group_size > 0 && points.rows() % group_size == 0, "MiniPointNet: ", points.rows(),
            " points are not a whole number of patches of ", group_size);
    c.rows = points.rows();
    c.groups = c.rows / group_size;
    c.group_size = group_size;
    MatMap<T> z1 = c.z1.view(c.rows, h1);
    lin1.forward(points, z1);
  }
  // from bn1's output a1 to bn3's input z3: ReLU, lin2, the patch max, lin3 with its patch term once per patch
  void middle(Cache& c) {
    const Eigen::Index R = c.rows, G = c.groups, K = c.group_size;
    MatMap<T> a1 = c.a1.view(R, h1), f = c.f.view(R, h2), m = c.m.view(G, h2), z3 = c.z3.view(R, h3);
    nn::activation_forward<nn::ReLU>(a1.data(), a1.data(), static_cast<std::size_t>(a1.size()));
    lin2.forward(a1, f);
    nn::MaxPoolGroups<T>::forward(f, m, K, &c.pool1);
    // z3 = [m ; f] W3^T + b3 with the patch term computed once per patch
    MatMap<T> pm = w_patch_.view(G, h3);
    const auto w_max = lin3.weight.value.leftCols(h2);
    const auto w_pt = lin3.weight.value.rightCols(h2);
    nn::matmul_nt<T>(m, w_max, pm);
    pm.rowwise() += lin3.bias.value.row(0);
    nn::matmul_nt<T>(f, w_pt, z3);
    nn::for_row_chunks(G, K * h3, [&](Eigen::Index g0, Eigen::Index g1) {
      for (Eigen::Index g = g0; g < g1; ++g) z3.middleRows(g * K, K).rowwise() += pm.row(g);
    });
  }
  // from bn3's output a3 to the tokens: ReLU, lin4, the patch max
  void last(Out<T> tokens, Cache& c) {
    const Eigen::Index R = c.rows, G = c.groups, K = c.group_size;
    nn::check_shape(tokens, G, Dout, "MiniPointNet::forward output");
    MatMap<T> a3 = c.a3.view(R, h3), z4 = c.z4.view(R, Dout);
    nn::activation_forward<nn::ReLU>(a3.data(), a3.data(), static_cast<std::size_t>(a3.size()));
    lin4.forward(a3, z4);
    nn::MaxPoolGroups<T>::forward(z4, tokens, K, &c.pool2);
  }
  // backward from the tokens to bn3's output gradient (w_da3_)
  void backward_last(In<T> dtokens, Cache& c) {
    const Eigen::Index R = c.rows, G = c.groups;
    nn::check_shape(dtokens, G, Dout, "MiniPointNet::backward token gradient");
    const MatMap<T> a3 = c.a3.view(R, h3);
    MatMap<T> dz4 = w_dz4_.view(R, Dout), da3 = w_da3_.view(R, h3);
    nn::MaxPoolGroups<T>::backward(dtokens, c.pool2, dz4);
    Out<T> da3_out(da3);
    lin4.backward(a3, dz4, &da3_out);
    nn::activation_backward<nn::ReLU>(a3.data(), a3.data(), da3.data(), da3.data(), static_cast<std::size_t>(da3.size()));
  }
  // backward from bn3's input gradient (w_dz3_) to bn1's output gradient (w_da1_)
  void backward_middle(Cache& c) {
    const Eigen::Index R = c.rows, G = c.groups, K = c.group_size;
    const MatMap<T> a1 = c.a1.view(R, h1), f = c.f.view(R, h2), m = c.m.view(G, h2);
    MatMap<T> dz3 = w_dz3_.view(R, h3), dpatch = w_patch_.view(G, h3), dm = w_dm_.view(G, h2), df = w_df_.view(R, h2);
    MatMap<T> da1 = w_da1_.view(R, h1);
    // lin3 split: the patch term's gradient is the sum over the patch's points
    nn::for_row_chunks(G, K * h3, [&](Eigen::Index g0, Eigen::Index g1) {
      for (Eigen::Index g = g0; g < g1; ++g) dpatch.row(g) = dz3.middleRows(g * K, K).colwise().sum();
    });
    auto g_max = lin3.weight.grad.leftCols(h2);
    auto g_pt = lin3.weight.grad.rightCols(h2);
    nn::matmul_tn<T>(dpatch, m, g_max, true);
    nn::matmul_tn<T>(dz3, f, g_pt, true);
    nn::add_column_sums<T>(dpatch, lin3.bias.grad.row(0), reduce_);
    nn::matmul_nn<T>(dpatch, lin3.weight.value.leftCols(h2), dm);
    nn::matmul_nn<T>(dz3, lin3.weight.value.rightCols(h2), df);
    const std::int32_t* am = c.pool1.argmax.data();
    nn::for_row_chunks(G, K * h2, [&](Eigen::Index g0, Eigen::Index g1) {
      for (Eigen::Index g = g0; g < g1; ++g)
        for (Eigen::Index col = 0; col < h2; ++col) df(g * K + am[g * h2 + col], col) += dm(g, col);
    });
    Out<T> da1_out(da1);
    lin2.backward(a1, df, &da1_out);
    nn::activation_backward<nn::ReLU>(a1.data(), a1.data(), da1.data(), da1.data(), static_cast<std::size_t>(da1.size()));
  }

  nn::ReduceScratch reduce_;  // lin3's bias gradient (its patch term)
  Cache scratch_;
  Workspace<T> w_patch_, w_dz4_, w_da3_, w_dz3_, w_dm_, w_df_, w_da1_, w_dz1_;
};

}  // namespace pprl::encoder
