#pragma once
// The PPRL+Aux reconstruction loss (docs/reference.md section 5.5), a policy of MaskedReconstruction:
//   chamfer_weight * CD + colour_weight * MSE_rgb,
// CD = mean over all groups of [mean_i min_j |p_i - g_j|^2 + mean_j min_i |g_j - p_i|^2] on xyz (squared L2,
// as PyTorch3D's knn_points), MSE_rgb = mean over all groups, points and channels of (p_rgb_i - g_rgb_nn(i))^2
// with nn(i) the ground-truth point nearest to predicted point i. Padding groups count in both denominators
// and contribute zero (the reference zeroes prediction and target there). The nearest neighbours come from the
// SIMD Chamfer kernel; the gradient is written in the same pass.
#include <vector>

#include "pprl/core/parallel.hpp"
#include "pprl/kernels/chamfer.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::aux {

/// The loss and its parts.
struct LossValue {
  double total = 0, chamfer = 0, colour = 0;
};

/// Chamfer (xyz) plus colour (rgb of the nearest target point) between predicted and target patches of K
/// points with P features each (3: xyz; 6: xyz + rgb, colour term used).
template <int K, int P, class T = float>
struct ChamferColourLoss {
  static_assert(P == 3 || P == 6, "ChamferColourLoss: a point has 3 (xyz) or 6 (xyz+rgb) features");
  static constexpr int group_size = K;
  static constexpr int point_features = P;
  double chamfer_weight = 0.5;  ///< the reference's chamfer_loss_coeff
  double colour_weight = 0.1;   ///< the reference's color_loss_coeff (unused when P is 3)
  int threads = 0;              ///< 0: the default number of threads

  /// pred, target: [groups, K*P] (a row is one patch, point-major); padding[g] marks groups that are padding
  /// (null: none). Writes d total / d pred into dpred ([groups, K*P], zero on padding groups).
  LossValue forward_backward(nn::In<T> pred, nn::In<T> target, const bool* padding, nn::Out<T> dpred) {
    const Eigen::Index R = pred.rows();
    nn::check_shape(pred, R, K * P, "ChamferColourLoss prediction");
    nn::check_shape(target, R, K * P, "ChamferColourLoss target");
    nn::check_shape(dpred, R, K * P, "ChamferColourLoss prediction gradient");
    require(R > 0, "ChamferColourLoss: no groups");
    per_group_.assign(static_cast<std::size_t>(2 * R), 0.0);
    const double cd_scale = chamfer_weight / (static_cast<double>(R) * K);  // d(weight * CD) / d(point distance)
    const double rgb_scale = colour_weight / (static_cast<double>(R) * K * 3);
    parallel_for(R, threads, [&](std::int64_t g) {
      T* dp = dpred.data() + g * K * P;
      std::fill(dp, dp + K * P, T(0));
      if (padding && padding[g]) return;
      const T* p = pred.data() + g * K * P;
      const T* q = target.data() + g * K * P;
      T d_pq[K], d_qp[K];
      Index i_pq[K], i_qp[K];
      // the kernel's scratch on this thread's stack: nothing allocated, whichever thread runs which group
      alignas(64) T scratch[kernels::nearest_scratch_size<T>(K)];
      kernels::nearest_neighbours<T>(p, K, P, q, K, P, d_pq, i_pq, scratch);
      kernels::nearest_neighbours<T>(q, K, P, p, K, P, d_qp, i_qp, scratch);
      double cd = 0, rgb = 0;
      for (int i = 0; i < K; ++i) {
        cd += d_pq[i] + d_qp[i];
        const T* qi = q + i_pq[i] * P;  // pred i -> its nearest target
        for (int k = 0; k < 3; ++k) dp[i * P + k] += static_cast<T>(2 * cd_scale) * (p[i * P + k] - qi[k]);
        const T* pj = p + i_qp[i] * P;  // target i -> its nearest prediction
        for (int k = 0; k < 3; ++k) dp[i_qp[i] * P + k] += static_cast<T>(2 * cd_scale) * (pj[k] - q[i * P + k]);
        if constexpr (P == 6)
          for (int k = 3; k < 6; ++k) {
            const T e = p[i * P + k] - qi[k];
            rgb += static_cast<double>(e) * e;
            dp[i * P + k] = static_cast<T>(2 * rgb_scale) * e;
          }
      }
      per_group_[2 * g] = cd / K;
      per_group_[2 * g + 1] = rgb;
    });
    LossValue v;
    double cd = 0, rgb = 0;
    for (Eigen::Index g = 0; g < R; ++g) {
      cd += per_group_[2 * g];
      rgb += per_group_[2 * g + 1];
    }
    v.chamfer = cd / static_cast<double>(R);
    v.colour = P == 6 ? rgb / (static_cast<double>(R) * K * 3) : 0.0;
    v.total = chamfer_weight * v.chamfer + (P == 6 ? colour_weight * v.colour : 0.0);
    return v;
  }

 private:
  std::vector<double> per_group_;
};

}  // namespace pprl::aux
