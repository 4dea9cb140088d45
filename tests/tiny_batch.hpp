#pragma once
// A random batch of transitions for an agent's tests: ragged clouds of 20 to 49 points (xyz in [-1, 1], rgb in
// [0, 1)), states, actions and rewards in [-1, 1], 20 % terminated.
#include <vector>

#include "pprl/core/random.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::test {

template <class SacT>
typename SacT::Batch make_batch(Eigen::Index B, std::uint64_t seed) {
  Rng rng(seed);
  typename SacT::Batch b;
  std::vector<float> v;
  for (auto* ob : {&b.obs, &b.next_obs}) {
    ob->states.resize(B, SacT::state_dim);
    for (Eigen::Index i = 0; i < ob->states.size(); ++i) ob->states.data()[i] = static_cast<float>(rng.uniform(-1, 1));
    ob->batch = B;
    for (Eigen::Index c = 0; c < B; ++c) {
      const int n = 20 + static_cast<int>(rng.below(30));  // ragged: 20 to 49 points
      v.resize(static_cast<std::size_t>(n) * 6);
      for (int i = 0; i < n; ++i) {
        for (int k = 0; k < 3; ++k) v[static_cast<std::size_t>(i * 6 + k)] = static_cast<float>(rng.uniform(-1, 1));
        for (int k = 3; k < 6; ++k) v[static_cast<std::size_t>(i * 6 + k)] = static_cast<float>(rng.uniform());
      }
      ob->clouds.push_back({v.data(), n});
    }
  }
  b.actions.resize(B, SacT::A);
  for (Eigen::Index i = 0; i < b.actions.size(); ++i) b.actions.data()[i] = static_cast<float>(rng.uniform(-1, 1));
  b.rewards.resize(B, 1);
  b.terminated.resize(B, 1);
  for (Eigen::Index i = 0; i < B; ++i) {
    b.rewards(i, 0) = static_cast<float>(rng.uniform(-1, 1));
    b.terminated(i, 0) = rng.uniform() < 0.2 ? 1.0f : 0.0f;
  }
  b.truncated = nn::Mat<float>::Zero(B, 1);
  return b;
}

}  // namespace pprl::test
