#pragma once
// Batches and agents shared by the benchmarks: random transition batches (states only; the paper's 800-point
// xyz+rgb clouds; clouds like the DART tasks', 104 to 144 points: up to 128 scene points plus 16 target points,
// xyz in the tasks' normalised range, rgb in [0, 1]) and the paper-size PPRL and PPRL+Aux agents (encoder d 384 x
// 3 blocks, heads 3 x 1024 ELU, state 47, 12 actions).
#include <vector>

#include "pprl/aux/reconstruction.hpp"
#include "pprl/encoder/encoder.hpp"
#include "pprl/rl/sac.hpp"

namespace pprl::bench {

using namespace pprl::rl;
using namespace pprl::encoder;

template <class SacT>
typename SacT::Batch state_batch(Eigen::Index B, std::uint64_t seed) {
  Rng rng(seed);
  typename SacT::Batch b;
  for (auto* ob : {&b.obs, &b.next_obs}) {
    ob->states.resize(B, SacT::state_dim);
    for (Eigen::Index i = 0; i < ob->states.size(); ++i) ob->states.data()[i] = static_cast<float>(rng.normal());
    ob->batch = B;
  }
  b.actions.resize(B, SacT::A);
  for (Eigen::Index i = 0; i < b.actions.size(); ++i) b.actions.data()[i] = static_cast<float>(rng.uniform(-1, 1));
  b.rewards = nn::Mat<float>::Random(B, 1);
  b.terminated = b.truncated = nn::Mat<float>::Zero(B, 1);
  return b;
}

template <class SacT>
typename SacT::Batch cloud_batch(Eigen::Index B, std::uint64_t seed) {
  auto b = state_batch<SacT>(B, seed);
  Rng rng(seed + 1);
  std::vector<float> v(800 * 6);
  for (auto* ob : {&b.obs, &b.next_obs})
    for (Eigen::Index c = 0; c < B; ++c) {
      for (int i = 0; i < 800; ++i) {
        for (int k = 0; k < 3; ++k) v[static_cast<std::size_t>(i * 6 + k)] = static_cast<float>(rng.uniform(-1, 1));
        for (int k = 3; k < 6; ++k) v[static_cast<std::size_t>(i * 6 + k)] = static_cast<float>(rng.uniform());
      }
      ob->clouds.push_back({v.data(), 800});
    }
  return b;
}

template <class SacT>
typename SacT::Batch task_like_batch(Eigen::Index B, std::uint64_t seed) {
  Rng rng(seed);
  typename SacT::Batch b;
  std::vector<float> v;
  for (auto* ob : {&b.obs, &b.next_obs}) {
    ob->states.resize(B, SacT::state_dim);
    for (Eigen::Index i = 0; i < ob->states.size(); ++i) ob->states.data()[i] = static_cast<float>(rng.uniform(-1, 1));
    ob->batch = B;
    for (Eigen::Index c = 0; c < B; ++c) {
      const int n = 104 + static_cast<int>(rng.below(41));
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
  b.rewards = nn::Mat<float>::Random(B, 1);
  b.terminated = b.truncated = nn::Mat<float>::Zero(B, 1);
  return b;
}

using PaperNet = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>, MiniPointNet<6, 384>,
                                   Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, MaskedPadding>;
using PaperAuxNet = aux::AuxPointPatchEncoder<
    PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>, MiniPointNet<6, 384>,
                      Transformer<384, 3, 6, 3>, nn::SequencePooling<384>, 47, ReferencePadding<-1>>>;
using PprlSac = Sac<CloudEncoder<PaperNet, 6>, 12>;
using AuxSac = Sac<AuxCloudEncoder<PaperAuxNet, 6>, 12>;

}  // namespace pprl::bench
