#pragma once
// The tanh-squashed Gaussian policy of the reference SAC (parllel's SquashedGaussian): the actor's output row
// is [mean (A) ; log_std (A)], log_std is clamped to [-20, 2], u = mean + std * eps, a = tanh(u), and
//   log pi(a) = sum_k [ -eps_k^2 / 2 - log_std_k - log(2 pi) / 2 ] - sum_k log(1 - tanh(u_k)^2 + 1e-8)
// (the exact density of the squashed sample, with the reference's 1e-8 inside the logarithm). The backward
// is the reparameterised gradient with eps held fixed.
#include <cmath>
#include <numbers>

#include "pprl/core/random.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::rl {

/// How actions are drawn from the policy.
enum class ActMode {
  stochastic,     ///< a = tanh(mean + std * eps)
  deterministic,  ///< a = tanh(mean)
  fixed_std,      ///< a = tanh(mean + fixed_std * eps): the reference's warm-up (pretrain_std 0.75)
  uniform         ///< a uniform in [-1, 1]^A, ignoring the policy (SB3's and rl-tools' warm-up)
};

/// Squashed Gaussian with A action dimensions; T the scalar type.
template <int A, class T = float>
struct TanhGaussian {
  static constexpr double min_log_std = -20.0, max_log_std = 2.0;
  static constexpr double log_eps = 1e-8;

  /// What backward needs: eps, the clamped log_std (and whether it was inside the clamp), tanh(u).
  struct Cache {
    nn::Mat<T> eps, log_std, squashed;
    nn::Mat<unsigned char> inside;
  };

  /// Samples actions [B, A] and their log-probabilities [B, 1] from params [B, 2A]; keeps the cache when given.
  static void sample(nn::In<T> params, Rng& rng, nn::Out<T> actions, nn::Out<T> log_prob, Cache* cache = nullptr) {
    const Eigen::Index B = params.rows();
    nn::check_shape(params, B, 2 * A, "TanhGaussian::sample parameters");
    nn::check_shape(actions, B, A, "TanhGaussian::sample actions");
    nn::check_shape(log_prob, B, 1, "TanhGaussian::sample log-probabilities");
    if (cache) {
      cache->eps.resize(B, A);
      cache->log_std.resize(B, A);
      cache->squashed.resize(B, A);
      cache->inside.resize(B, A);
    }
    const T half_log_2pi = static_cast<T>(0.5 * std::log(2.0 * std::numbers::pi));
    for (Eigen::Index b = 0; b < B; ++b) {
      T lp = 0;
      for (int k = 0; k < A; ++k) {
        const T raw = params(b, A + k);
        const T ls = std::clamp(raw, static_cast<T>(min_log_std), static_cast<T>(max_log_std));
        const T eps = static_cast<T>(rng.normal());
        const T u = params(b, k) + std::exp(ls) * eps;
        const T a = std::tanh(u);
        actions(b, k) = a;
        lp += -T(0.5) * eps * eps - ls - half_log_2pi - std::log(T(1) - a * a + static_cast<T>(log_eps));
        if (cache) {
          cache->eps(b, k) = eps;
          cache->log_std(b, k) = ls;
          cache->squashed(b, k) = a;
          cache->inside(b, k) = raw >= static_cast<T>(min_log_std) && raw <= static_cast<T>(max_log_std);
        }
      }
      log_prob(b, 0) = lp;
    }
  }

  /// d params [B, 2A] from d actions [B, A] and d log_prob [B, 1] (reparameterised, eps fixed).
  static void backward(const Cache& c, nn::In<T> d_actions, nn::In<T> d_log_prob, nn::Out<T> d_params) {
    const Eigen::Index B = c.eps.rows();
    nn::check_shape(d_params, B, 2 * A, "TanhGaussian::backward parameter gradient");
    for (Eigen::Index b = 0; b < B; ++b)
      for (int k = 0; k < A; ++k) {
        const T a = c.squashed(b, k), one_minus = T(1) - a * a;
        // d log pi / d u from the tanh correction: 2 a (1 - a^2) / (1 - a^2 + 1e-8)
        const T dlp_du = T(2) * a * one_minus / (one_minus + static_cast<T>(log_eps));
        const T du = d_actions(b, k) * one_minus + d_log_prob(b, 0) * dlp_du;
        const T sigma_eps = std::exp(c.log_std(b, k)) * c.eps(b, k);
        d_params(b, k) = du;
        // u depends on log_std through std * eps; the Gaussian term contributes -1 (eps is fixed)
        d_params(b, A + k) = c.inside(b, k) ? du * sigma_eps - d_log_prob(b, 0) : T(0);
      }
  }

  /// Actions without log-probabilities for acting: deterministic tanh(mean), or a draw with the policy's std or
  /// with a fixed std, or uniform.
  static void act(nn::In<T> params, Rng& rng, ActMode mode, double fixed_std, nn::Out<T> actions) {
    const Eigen::Index B = params.rows();
    nn::check_shape(params, B, 2 * A, "TanhGaussian::act parameters");
    nn::check_shape(actions, B, A, "TanhGaussian::act actions");
    for (Eigen::Index b = 0; b < B; ++b)
      for (int k = 0; k < A; ++k) {
        const T mean = params(b, k);
        const T ls = std::clamp(params(b, A + k), static_cast<T>(min_log_std), static_cast<T>(max_log_std));
        switch (mode) {
          case ActMode::deterministic: actions(b, k) = std::tanh(mean); break;
          case ActMode::stochastic: actions(b, k) = std::tanh(mean + std::exp(ls) * static_cast<T>(rng.normal())); break;
          case ActMode::fixed_std:
            actions(b, k) = std::tanh(mean + static_cast<T>(fixed_std) * static_cast<T>(rng.normal()));
            break;
          case ActMode::uniform: actions(b, k) = static_cast<T>(rng.uniform(-1.0, 1.0)); break;
        }
      }
  }
};

}  // namespace pprl::rl
