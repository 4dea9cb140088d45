// The PointPatchRL observation pipeline on a synthetic scene: a coloured table-top scene is sampled as a point
// cloud, preprocessed as in the paper's appendix (crop, target points, subsample to 800, per-cloud
// normalisation), cut into patches (FPS centres at ratio 1/16, 32 nearest neighbours), and a batch of such
// observations runs through a mini-PointNet, one transformer block and sequence pooling. It prints what each
// stage produced and how long it took.
//
// Usage: patch_demo [--batch B] [--seed S]
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "pprl/pprl.hpp"
#include "pprl/nn.hpp"

using namespace pprl;
using namespace pprl::nn;

namespace {

// A table top (grey), a red box and a blue cylinder-ish blob, with the floor below the crop.
PointCloud<6> scene(Rng& rng, Index n) {
  std::vector<float> v;
  v.reserve(static_cast<std::size_t>(n * 6));
  for (Index i = 0; i < n; ++i) {
    const double u = rng.uniform();
    double p[3], c[3];
    if (u < 0.45) {  // table
      p[0] = rng.uniform(-0.6, 0.6), p[1] = rng.uniform(-0.4, 0.4), p[2] = 0.0;
      c[0] = c[1] = c[2] = 0.6;
    } else if (u < 0.7) {  // box
      p[0] = rng.uniform(0.1, 0.3), p[1] = rng.uniform(-0.1, 0.1), p[2] = rng.uniform(0.0, 0.2);
      c[0] = 0.8, c[1] = 0.1, c[2] = 0.1;
    } else if (u < 0.9) {  // blob
      const double a = rng.uniform(0, 6.283), r = 0.06;
      p[0] = -0.2 + r * std::cos(a), p[1] = 0.1 + r * std::sin(a), p[2] = rng.uniform(0.0, 0.3);
      c[0] = 0.1, c[1] = 0.2, c[2] = 0.9;
    } else {  // floor, to be cropped away
      p[0] = rng.uniform(-1, 1), p[1] = rng.uniform(-1, 1), p[2] = -0.7;
      c[0] = c[1] = c[2] = 0.3;
    }
    for (int k = 0; k < 3; ++k) v.push_back(static_cast<float>(p[k]));
    for (int k = 0; k < 3; ++k) v.push_back(static_cast<float>(c[k]));
  }
  return PointCloud<6>(std::move(v));
}

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

int main(int argc, char** argv) {
  Index batch = 16;
  std::uint64_t seed = 0;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--batch") && i + 1 < argc) batch = std::atol(argv[++i]);
    else if (!std::strcmp(argv[i], "--seed") && i + 1 < argc) seed = std::strtoull(argv[++i], nullptr, 10);
    else {
      std::fprintf(stderr, "usage: %s [--batch B] [--seed S]\n", argv[0]);
      return 2;
    }
  }
  Rng rng(seed);
  try {
    auto t0 = std::chrono::steady_clock::now();
    CloudBatch<6> obs;
    for (Index b = 0; b < batch; ++b) {
      auto cloud = scene(rng, 1500 + static_cast<Index>(rng.below(600)));
      cloud = crop_box(cloud, Box{{-10, -10, -0.5}, {10, 10, 10}});
      cloud = append_target_points(cloud, {0.2, 0.0, 0.25}, 0.14, 50, {1.0, 0.0, 0.0}, rng);
      cloud = random_subsample(cloud, 800, rng);
      cloud = normalize_per_cloud(cloud);
      obs.push_back(cloud.view());
    }
    obs.validate();
    std::printf("preprocessed %lld observations (%lld points) in %.2f ms\n", static_cast<long long>(obs.size()),
                static_cast<long long>(obs.total_points()), ms_since(t0));

    t0 = std::chrono::steady_clock::now();
    kernels::FpsOptions fps;  // ratio 1/16
    fps.random_start = true;
    const auto centres = kernels::fps_batch(obs.view(), fps, &rng);
    const auto groups = kernels::knn_batch<32>(obs.view(), centres);
    std::printf("patched: %lld centres (%lld per cloud of 800), 32 neighbours each, in %.2f ms\n",
                static_cast<long long>(centres.values.size()), static_cast<long long>(centres.count(0)),
                ms_since(t0));

    // Tokens: rel. xyz + rgb -> Linear(6->128) BN ReLU Linear(128->256) -> max over the patch -> 384 features
    // (a shortened mini-PointNet), padded to the longest cloud, then one block and sequence pooling.
    const Index G = static_cast<Index>(centres.values.size());
    Mat<float> patch_in(G * 32, 6);
    for (Index g = 0; g < G; ++g) {
      const float* c = obs.data() + centres.values[g] * 6;
      for (Index s = 0; s < 32; ++s) {
        const float* p = obs.data() + groups[g * 32 + s] * 6;
        for (int k = 0; k < 3; ++k) patch_in(g * 32 + s, k) = p[k] - c[k];
        for (int k = 3; k < 6; ++k) patch_in(g * 32 + s, k) = p[k];
      }
    }
    t0 = std::chrono::steady_clock::now();
    Mlp<float, WithBatchNorm, ReLU, 6, 128, 384> pointnet(rng);
    Mat<float> point_features(G * 32, 384), tokens_flat(G, 384);
    pointnet.forward(patch_in, point_features, Mode::eval);
    MaxPoolGroups<float>::forward(point_features, tokens_flat, 32);
    Index L = 0;
    for (Index b = 0; b < obs.size(); ++b) L = std::max(L, centres.count(b));
    Mat<float> tokens = Mat<float>::Zero(obs.size() * L, 384), centre_xyz = Mat<float>::Zero(obs.size() * L, 3);
    std::vector<char> padding(static_cast<std::size_t>(obs.size() * L), 1);
    for (Index b = 0; b < obs.size(); ++b)
      for (Index t = 0; t < centres.count(b); ++t) {
        const Index g = centres.offsets[b] + t;
        tokens.row(b * L + t) = tokens_flat.row(g);
        for (int k = 0; k < 3; ++k) centre_xyz(b * L + t, k) = obs.data()[centres.values[g] * 6 + k];
        padding[static_cast<std::size_t>(b * L + t)] = 0;
      }
    Mat<float> pos(obs.size() * L, 384), x(obs.size() * L, 384), y(obs.size() * L, 384), emb(obs.size(), 384);
    SinusoidalEmbedding<384>{}.forward(centre_xyz, pos);
    x = tokens + pos;
    TransformerBlock<384, 6, 3> block(rng);
    const auto* kp = reinterpret_cast<const bool*>(padding.data());
    block.forward(x, y, obs.size(), L, AttentionMask{kp, nullptr}, Mode::eval);
    SequencePooling<384> pool(rng);
    pool.forward(y, emb, obs.size(), L, kp);
    std::printf("encoded %lld observations to %lld-d embeddings in %.2f ms (first values %.4f %.4f %.4f)\n",
                static_cast<long long>(obs.size()), static_cast<long long>(emb.cols()), ms_since(t0), emb(0, 0),
                emb(0, 1), emb(0, 2));
    if (!emb.allFinite()) {
      std::fprintf(stderr, "non-finite embedding\n");
      return 1;
    }
  } catch (const pprl::Error& e) {
    std::fprintf(stderr, "pprl error: %s\n", dynamic_cast<const std::exception&>(e).what());
    return 1;
  }
  return 0;
}
