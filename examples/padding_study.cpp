// Does masking the padding learn at least as well as the reference's unmasked padding? A supervised proxy
// until the SAC agent exists: each cloud has 200..800 points (13..50 patches, so a batch is heavily padded) of
// grey clutter plus 50 red "target" points around a random position (as OpenCabinetDrawer marks its target);
// the encoder (the paper's tokenizer, patching and block structure at width 128) and a Linear head regress the
// target position. Both padding policies start from the same weights and see the same data stream; the
// validation MSE is measured in evaluation mode on 128 fixed clouds in mixed-size batches of 32.
//
// Usage: padding_study --padding masked|reference [--steps S] [--seed S] [--batch B] [--eval-every E]
//                      [--precision fp32|bf16]   (the matmul precision: bf16 operands, float accumulation)
// Prints CSV: step,train_mse,val_mse.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "pprl/pprl.hpp"

using namespace pprl;
using namespace pprl::encoder;
using nn::Mat;
using nn::Mode;

namespace {

constexpr int D = 128;
template <class Pad>
using Encoder = PointPatchEncoder<FarthestPointSampler<Ratio<1, 16>, RandomStart>, KnnGrouper<32>, MiniPointNet<6, D>,
                                  Transformer<D, 3, 4, 3>, nn::SequencePooling<D>, 0, Pad>;

struct Sample {
  PointCloud<6> cloud;
  std::array<float, 3> target;
};

Sample make_sample(Rng& rng) {
  const Index n = 200 + static_cast<Index>(rng.below(601));
  std::vector<float> v;
  v.reserve(static_cast<std::size_t>(n * 6));
  std::array<float, 3> t;
  for (auto& c : t) c = static_cast<float>(rng.uniform(-0.4, 0.4));
  for (Index i = 0; i < n - 50; ++i) {
    const float grey = static_cast<float>(rng.uniform(0.3, 0.7));
    for (int c = 0; c < 3; ++c) v.push_back(static_cast<float>(rng.uniform(-0.6, 0.6)));
    for (int c = 0; c < 3; ++c) v.push_back(grey);
  }
  for (Index i = 0; i < 50; ++i) {
    for (int c = 0; c < 3; ++c) v.push_back(t[c] + static_cast<float>(rng.uniform(-0.07, 0.07)));
    v.push_back(1.0f), v.push_back(0.0f), v.push_back(0.0f);
  }
  return {PointCloud<6>(std::move(v)), t};
}

template <class Pad>
int run(int steps, std::uint64_t seed, Index batch_size, int eval_every) {
  Rng init(seed);
  Encoder<Pad> enc(init, seed + 1);
  nn::Linear<D, 3> head(init, nn::Init::trunc_normal);
  nn::Adam<float> opt(3e-4);
  Rng val_rng(1000 + seed), data(2000 + seed);
  std::vector<Sample> val;
  for (int i = 0; i < 128; ++i) val.push_back(make_sample(val_rng));
  typename Encoder<Pad>::Cache cache;
  Mat<float> none(batch_size, 0), emb(batch_size, D), pred(batch_size, 3), dpred(batch_size, 3),
      demb(batch_size, D);
  auto validate = [&] {
    double se = 0;
    Mat<float> e(32, D), p(32, 3), st(32, 0);
    for (std::size_t s = 0; s < val.size(); s += 32) {
      CloudBatch<6> b;
      for (std::size_t i = s; i < s + 32; ++i) b.push_back(val[i].cloud.view());
      enc.forward(b.view(), st, e, Mode::eval);
      head.forward(e, p);
      for (Index i = 0; i < 32; ++i)
        for (int c = 0; c < 3; ++c) se += std::pow(p(i, c) - val[s + i].target[c], 2);
    }
    return se / (val.size() * 3.0);
  };
  std::printf("step,train_mse,val_mse\n");
  std::printf("0,,%.6f\n", validate());
  double train_acc = 0;
  int train_n = 0;
  for (int step = 1; step <= steps; ++step) {
    CloudBatch<6> b;
    std::vector<Sample> samples;
    for (Index i = 0; i < batch_size; ++i) samples.push_back(make_sample(data));
    for (auto& s : samples) b.push_back(s.cloud.view());
    enc.forward(b.view(), none, emb, Mode::train, &cache);
    head.forward(emb, pred);
    double mse = 0;
    for (Index i = 0; i < batch_size; ++i)
      for (int c = 0; c < 3; ++c) {
        const float e = pred(i, c) - samples[i].target[c];
        mse += static_cast<double>(e) * e;
        dpred(i, c) = 2.0f * e / static_cast<float>(batch_size * 3);
      }
    train_acc += mse / (batch_size * 3.0);
    ++train_n;
    nn::zero_grad(enc);
    nn::zero_grad(head);
    nn::Out<float> demb_out(demb);
    head.backward(emb, dpred, &demb_out);
    enc.backward(demb, cache);
    opt.step(enc, head);
    if (step % eval_every == 0 || step == steps) {
      std::printf("%d,%.6f,%.6f\n", step, train_acc / train_n, validate());
      std::fflush(stdout);
      train_acc = 0;
      train_n = 0;
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  std::string padding = "masked";
  int steps = 400, eval_every = 50;
  std::uint64_t seed = 1;
  Index batch = 32;
  for (int i = 1; i < argc; ++i) {
    auto next = [&](const char* what) {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "padding_study: %s needs a value\n", what);
        std::exit(2);
      }
      return std::string(argv[++i]);
    };
    const std::string a = argv[i];
    if (a == "--padding") padding = next("--padding");
    else if (a == "--steps") steps = std::stoi(next("--steps"));
    else if (a == "--seed") seed = std::stoull(next("--seed"));
    else if (a == "--batch") batch = std::stol(next("--batch"));
    else if (a == "--eval-every") eval_every = std::stoi(next("--eval-every"));
    else if (a == "--precision") {
      try {
        nn::set_matmul_precision(nn::parse_matmul_precision(next("--precision")));
      } catch (const std::invalid_argument& e) {
        std::fprintf(stderr, "padding_study: %s\n", e.what());
        return 2;
      }
    } else {
      std::fprintf(stderr, "usage: padding_study --padding masked|reference [--steps S] [--seed S] [--batch B] [--eval-every E] "
                   "[--precision fp32|bf16]\n");
      return 2;
    }
  }
  if (steps < 1 || batch < 1 || eval_every < 1) {
    std::fprintf(stderr, "padding_study: steps, batch and eval-every must be positive\n");
    return 2;
  }
  if (padding == "masked") return run<MaskedPadding>(steps, seed, batch, eval_every);
  if (padding == "reference") return run<ReferencePadding<0>>(steps, seed, batch, eval_every);
  std::fprintf(stderr, "padding_study: --padding is masked or reference, got '%s'\n", padding.c_str());
  return 2;
}
