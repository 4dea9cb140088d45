#pragma once
// The parameter-free sinusoidal embedding of 3-D points used by PointPatchRL (docs/reference.md section 2):
// F = (D / 3 / 2) * 2 features per coordinate, F/2 frequencies w_k = T^(-2k/F), u_c = scale * 2 pi * p_c, and
// output d = 2 (F/2 c + k) = sin(u_c w_k), d + 1 = cos(u_c w_k) (coordinate-major, interleaved); columns past
// 3F are zero.
#include <cmath>
#include <numbers>

#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// Sinusoidal embedding of [rows, 3] points into [rows, D].
template <int D, class T = float>
struct SinusoidalEmbedding {
  static_assert(D >= 6, "SinusoidalEmbedding: D must allow at least one frequency per coordinate");
  static constexpr int per_coord = (D / 3 / 2) * 2;
  static constexpr int frequencies = per_coord / 2;
  double temperature = 10000.0;
  double scale = 1.0;

  /// pos: [rows, 3] -> out: [rows, D].
  void forward(In<T> pos, Out<T> out) const {
    check_cols(pos, 3, "SinusoidalEmbedding input");
    check_shape(out, pos.rows(), D, "SinusoidalEmbedding output");
    double omega[frequencies];
    for (int k = 0; k < frequencies; ++k)
      omega[k] = std::pow(temperature, -2.0 * k / static_cast<double>(per_coord));
    out.setZero();
    for (Eigen::Index r = 0; r < pos.rows(); ++r)
      for (int c = 0; c < 3; ++c) {
        const double u = scale * 2.0 * std::numbers::pi * static_cast<double>(pos(r, c));
        for (int k = 0; k < frequencies; ++k) {
          out(r, 2 * (frequencies * c + k)) = static_cast<T>(std::sin(u * omega[k]));
          out(r, 2 * (frequencies * c + k) + 1) = static_cast<T>(std::cos(u * omega[k]));
        }
      }
  }
};

}  // namespace pprl::nn
