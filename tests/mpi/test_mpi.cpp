// Data-parallel training over MPI ranks, run with mpirun -np 2 and -np 3 (each rank runs every case; every rank
// builds the same agents and the same global batches, and takes its rows): the collective's sums; moments and
// synchronised BatchNorm over the ranks against one process over all rows; R ranks with a global batch of 128
// (or the next multiple of R) against one process on the same batch (20 updates, parameters within 1e-5 relative;
// PPRL and PPRL+Aux);
// PPRL+Aux replicas bit-identical after 50 updates; a diverged replica named; unequal shares refused; the Trainer
// over ranks resuming bit-identically from its per-rank checkpoint files.
//
// Also the helper modes of tests/mpi/kill_rank.sh: `--train-then-die DIR` trains with a checkpoint, then rank 1
// kills itself in the middle of more training; `--resume DIR` resumes that checkpoint at the same world size.
#define DOCTEST_CONFIG_IMPLEMENT  // main() below: MPI first, then the cases
#include <doctest/doctest.h>

#include <algorithm>
#include <csignal>
#include <cstring>
#include <filesystem>
#include <string>
#include <vector>

#include "pprl/mpi/mpi.hpp"
#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/trainer.hpp"
#include "tiny_batch.hpp"

using namespace pprl;
using namespace pprl::rl;
using pprl::test::make_batch;
namespace fs = std::filesystem;

namespace {

mpi::World* g_world = nullptr;
mpi::World& world() { return *g_world; }

template <class Start, class Padding>
using SmallNet = encoder::PointPatchEncoder<encoder::FarthestPointSampler<encoder::Ratio<1, 8>, Start>,
                                            encoder::KnnGrouper<8, kernels::ShortCloud::repeat_nearest>,
                                            encoder::MiniPointNet<6, 16, float, 8, 16, 32>, encoder::Transformer<16, 1, 2, 2>,
                                            nn::SequencePooling<16>, 3, Padding>;
using Head = MlpHead<nn::ELU, 16>;
using PatchSac = Sac<CloudEncoder<SmallNet<encoder::RandomStart, encoder::MaskedPadding>, 6>, 2, Head, Head>;
using AuxSac = Sac<AuxCloudEncoder<aux::AuxPointPatchEncoder<SmallNet<encoder::RandomStart, encoder::ReferencePadding<-1>>, 1>, 6>,
                   2, Head, Head>;

// rows [b0, b1) of a batch
template <class SacT>
typename SacT::Batch rows_of(const typename SacT::Batch& all, Eigen::Index b0, Eigen::Index b1) {
  typename SacT::Batch b;
  for (auto [from, to] : {std::pair{&all.obs, &b.obs}, std::pair{&all.next_obs, &b.next_obs}}) {
    const auto v = from->clouds.view();
    for (Eigen::Index i = b0; i < b1; ++i) to->clouds.push_back(v.cloud(i));
    to->states = from->state_rows().middleRows(b0, b1 - b0);
    to->batch = b1 - b0;
  }
  b.actions = all.actions.middleRows(b0, b1 - b0);
  b.rewards = all.rewards.middleRows(b0, b1 - b0);
  b.terminated = all.terminated.middleRows(b0, b1 - b0);
  b.truncated = all.truncated.middleRows(b0, b1 - b0);
  return b;
}

// quiet: Adam with eps 1, so that a step is about lr * 0.1 * gradient; with the default eps a step is lr times the
// sign of the gradient wherever it is near zero, and the order of the sums flips such signs at random
template <class SacT>
SacT make_agent(int shards, std::uint64_t seed = 5, bool quiet = false) {
  SacConfig cfg;
  cfg.shards = shards;
  cfg.actor_lr = cfg.critic_lr = cfg.alpha_lr = quiet ? 3e-2 : 3e-3;
  if (quiet) cfg.adam_eps = 1.0;
  Rng init(seed);
  return SacT(cfg, typename SacT::Encoder(init, seed + 2), init, seed + 4);
}

// every parameter tensor and buffer of the agent
template <class SacT>
std::vector<std::vector<double>> tensors_of(SacT& sac) {
  std::vector<std::vector<double>> out;
  auto add = [&](const std::string&, auto& t) {
    out.emplace_back(t.value.data(), t.value.data() + t.value.size());
  };
  sac.for_each_param(add);
  sac.for_each_buffer(add);
  return out;
}

// over every parameter and buffer value: |a - b| / |a|, |a - b| / |a - start| and |a - start| / |a| (Euclidean)
struct Gap {
  double of_values = 0, of_change = 0, change = 0;
};
template <class SacT>
Gap relative_gap(SacT& a, SacT& b, const std::vector<std::vector<double>>& start) {
  const auto ta = tensors_of(a), tb = tensors_of(b);
  REQUIRE(ta.size() == tb.size());
  double d = 0, n = 0, c = 0;
  for (std::size_t k = 0; k < ta.size(); ++k)
    for (std::size_t i = 0; i < ta[k].size(); ++i) {
      d += (ta[k][i] - tb[k][i]) * (ta[k][i] - tb[k][i]);
      n += ta[k][i] * ta[k][i];
      c += (ta[k][i] - start[k][i]) * (ta[k][i] - start[k][i]);
    }
  return {std::sqrt(d / n), std::sqrt(d / c), std::sqrt(c / n)};
}

// the same path on every rank: rank 0's process id decides it
fs::path shared_temp_dir(const std::string& name) {
  std::vector<std::uint64_t> pids(static_cast<std::size_t>(world().size()));
  world().allgather(static_cast<std::uint64_t>(::getpid()), pids);
  return fs::temp_directory_path() / ("pprl_mpi_" + std::to_string(pids[0]) + "_" + name);
}

}  // namespace

TEST_CASE("mpi: the collective sums over the ranks and gathers one value from each") {
  const int R = world().size(), r = world().rank();
  REQUIRE(R >= 2);
  std::vector<double> d{1.0 + r, 0.5 * r, -3.0};
  world().allreduce_sum(d);
  CHECK(d[0] == doctest::Approx(R + R * (R - 1) / 2.0));
  CHECK(d[1] == doctest::Approx(0.25 * R * (R - 1)));
  CHECK(d[2] == -3.0 * R);
  std::vector<float> f{static_cast<float>(r), 1.0f};
  world().allreduce_sum(f);
  CHECK(f[0] == static_cast<float>(R * (R - 1) / 2));
  CHECK(f[1] == static_cast<float>(R));
  std::vector<std::uint64_t> all(static_cast<std::size_t>(R));
  world().allgather(100 + static_cast<std::uint64_t>(r), all);
  for (int k = 0; k < R; ++k) CHECK(all[static_cast<std::size_t>(k)] == 100u + static_cast<std::uint64_t>(k));
  CHECK(world().stats().bytes >= static_cast<std::int64_t>(3 * sizeof(double) + 2 * sizeof(float)));
}

TEST_CASE("mpi: moments and synchronised BatchNorm over the ranks equal one process over all rows") {
  const int R = world().size(), r = world().rank();
  constexpr int C = 5;
  const Eigen::Index per = 7 + 3;  // rows per rank
  Rng rng(11);
  nn::Mat<float> all(per * R, C), dy(per * R, C);
  for (Eigen::Index i = 0; i < all.size(); ++i) all.data()[i] = static_cast<float>(rng.uniform(-2, 3));
  for (Eigen::Index i = 0; i < dy.size(); ++i) dy.data()[i] = static_cast<float>(rng.uniform(-1, 1));
  const nn::Mat<float> mine = all.middleRows(per * r, per), dmine = dy.middleRows(per * r, per);

  nn::BatchNorm<C> whole, synced;
  Rng wr(3);
  for (Eigen::Index c = 0; c < C; ++c) whole.weight.value(0, c) = static_cast<float>(wr.uniform(0.5, 1.5));
  synced.weight.value = whole.weight.value;
  synced.sync = &world();
  // moments
  nn::ChannelMoments m_all, m_mine;
  whole.moments(all, m_all);
  synced.moments(mine, m_mine);
  m_mine.allreduce(world());
  CHECK(m_mine.n == per * R);
  for (int c = 0; c < C; ++c) {
    CHECK(m_mine.mean[c] == doctest::Approx(m_all.mean[c]).epsilon(1e-12));
    CHECK(m_mine.m2[c] == doctest::Approx(m_all.m2[c]).epsilon(1e-6));  // float deviations
  }
  // forward, running statistics, backward
  nn::Mat<float> y_all(per * R, C), y_mine(per, C), dx_all(per * R, C), dx_mine(per, C);
  typename nn::BatchNorm<C>::Cache c_all, c_mine;
  whole.forward(all, y_all, nn::Mode::train, &c_all);
  synced.forward(mine, y_mine, nn::Mode::train, &c_mine);
  CHECK((y_mine - y_all.middleRows(per * r, per)).cwiseAbs().maxCoeff() < 1e-5f);
  CHECK((synced.running_mean.value - whole.running_mean.value).cwiseAbs().maxCoeff() < 1e-6f);
  CHECK((synced.running_var.value - whole.running_var.value).cwiseAbs().maxCoeff() < 1e-6f);
  nn::Out<float> dxa(dx_all), dxm(dx_mine);
  whole.backward(all, dy, c_all, &dxa);
  synced.backward(mine, dmine, c_mine, &dxm);
  CHECK((dx_mine - dx_all.middleRows(per * r, per)).cwiseAbs().maxCoeff() < 1e-5f);
  std::vector<float> g(synced.weight.grad.data(), synced.weight.grad.data() + C);
  world().allreduce_sum(g);  // the weight's gradient: each rank has its rows' part
  for (int c = 0; c < C; ++c) CHECK(g[static_cast<std::size_t>(c)] == doctest::Approx(whole.weight.grad(0, c)).epsilon(1e-4));
  // without the collective, this rank's rows alone: other statistics
  nn::BatchNorm<C> alone;
  alone.weight.value = whole.weight.value;
  nn::Mat<float> y_alone(per, C);
  alone.forward(mine, y_alone, nn::Mode::train);
  CHECK((y_alone - y_all.middleRows(per * r, per)).cwiseAbs().maxCoeff() > 1e-3f);
}

namespace {
// R ranks with a global batch of 128 (or the next multiple of R) against one process on the whole batch cut into the
// same R * shards parts
template <class SacT>
void check_ranks_against_one() {
  const int R = world().size(), r = world().rank();
  const Eigen::Index B = (128 + R - 1) / R * R, share = B / R;  // 128 on 2 ranks, 129 on 3
  const int shards = 2;
  // one process, the whole batch, R * shards parts (the parts the ranks run), no collective
  SacT one = make_agent<SacT>(R * shards, 5, true), many = make_agent<SacT>(shards, 5, true);
  many.set_collective(&world());
  const auto start = tensors_of(one);
  for (int u = 0; u < 20; ++u) {
    const auto batch = make_batch<SacT>(B, 1000 + static_cast<std::uint64_t>(u));
    const UpdateInfo a = one.update(batch);
    const UpdateInfo b = many.update(rows_of<SacT>(batch, share * r, share * (r + 1)));
    CHECK(b.critic_loss == doctest::Approx(a.critic_loss).epsilon(1e-5));
    CHECK(b.actor_loss == doctest::Approx(a.actor_loss).epsilon(1e-5));
    CHECK(b.log_prob_mean == doctest::Approx(a.log_prob_mean).epsilon(1e-5));
    CHECK(b.aux_loss == doctest::Approx(a.aux_loss).epsilon(1e-5));
    if constexpr (SacT::Encoder::has_aux) CHECK(a.aux_loss > 0.0);
  }
  const Gap gap = relative_gap(one, many, start);
  MESSAGE("rank ", r, " of ", R, ": |one - ranks| / |one| ", gap.of_values, ", / |change| ", gap.of_change,
          "; |change| / |one| ", gap.change);
  CHECK(gap.of_values < 1e-5);
  CHECK(gap.of_change < 1e-5);
  CHECK(gap.change > 1e-3);  // the updates did move the parameters
  CHECK(one.updates == many.updates);
  std::vector<std::uint64_t> all(static_cast<std::size_t>(R));
  world().allgather(replica_hash(many), all);
  for (int k = 1; k < R; ++k) CHECK(all[static_cast<std::size_t>(k)] == all[0]);
  // and one process on rank 0's rows alone is another computation
  SacT alone = make_agent<SacT>(shards, 5, true);
  for (int u = 0; u < 3; ++u) alone.update(rows_of<SacT>(make_batch<SacT>(B, 1000 + static_cast<std::uint64_t>(u)), 0, share));
  SacT three = make_agent<SacT>(R * shards, 5, true);
  for (int u = 0; u < 3; ++u) three.update(make_batch<SacT>(B, 1000 + static_cast<std::uint64_t>(u)));
  CHECK(relative_gap(three, alone, start).of_change > 1e-3);
}
}  // namespace

TEST_CASE("mpi: R ranks with a global batch of 128 compute what one process computes on the whole batch") {
  SUBCASE("PPRL") { check_ranks_against_one<PatchSac>(); }
  // the reconstruction loss in the same parts (random FPS starts, masks and dropout from the parts' generators), and
  // the -1 padding of the embedding to the global batch's longest sequence
  SUBCASE("PPRL+Aux") { check_ranks_against_one<AuxSac>(); }
}

TEST_CASE("mpi: PPRL+Aux replicas stay bit-identical over 50 updates, and a diverged replica is named") {
  const int R = world().size(), r = world().rank();
  AuxSac sac = make_agent<AuxSac>(2, 8);
  sac.set_collective(&world());
  const std::uint64_t h0 = replica_hash(sac);
  for (int u = 0; u < 50; ++u) {
    // every rank its own rows (drawn with a rank's seed): the replicas agree through the sums alone
    sac.update(make_batch<AuxSac>(6, 5000 + 97 * static_cast<std::uint64_t>(r) + static_cast<std::uint64_t>(u)));
  }
  CHECK(replica_hash(sac) != h0);
  std::vector<std::uint64_t> all(static_cast<std::size_t>(R));
  world().allgather(replica_hash(sac), all);
  for (int k = 1; k < R; ++k) CHECK(all[static_cast<std::size_t>(k)] == all[0]);
  CHECK_NOTHROW(check_replicas(sac, world(), "after 50 updates"));
  // the last rank's replica moves a little: every rank hears which one
  if (r == R - 1) sac.q1_target.for_each_param([](const std::string&, nn::Param<float>& p) { p.value(0, 0) += 1e-6f; });
  CHECK_THROWS_WITH_AS(check_replicas(sac, world(), "after the change"),
                       doctest::Contains(("rank(s) " + std::to_string(R - 1) + " no longer").c_str()), DistributedError);
}

TEST_CASE("mpi: every rank must bring the same share of the batch") {
  const int r = world().rank();
  PatchSac sac = make_agent<PatchSac>(1);
  sac.set_collective(&world());
  CHECK_THROWS_WITH_AS(sac.update(make_batch<PatchSac>(r == 1 ? 5 : 4, 3)), doctest::Contains("rank 1 brings 5 rows"),
                       InvalidArgument);
}

namespace {

// PPRL+Aux on the point-cloud pendulum over the ranks: 2 environments per rank
using TinyPatch = encoder::PointPatchEncoder<encoder::FarthestPointSampler<encoder::Ratio<1, 8>, encoder::RandomStart>,
                                             encoder::KnnGrouper<8>, encoder::MiniPointNet<6, 16, float, 8, 16, 32>,
                                             encoder::Transformer<16, 1, 2, 2>, nn::SequencePooling<16>, 1,
                                             encoder::ReferencePadding<-1>>;
using PendulumSac = Sac<AuxCloudEncoder<aux::AuxPointPatchEncoder<TinyPatch, 1>, 6>, 1, MlpHead<nn::ELU, 16>, MlpHead<nn::ELU, 16>>;
using CloudReplay = ReplayBuffer<6, 1, 1>;

struct Run {
  Rng init{4};
  PendulumSac sac;
  VectorEnv<PointCloudPendulum> envs{std::vector<PointCloudPendulum>(2)};
  CloudReplay replay{2000, 2, std::size_t(1) << 26, rank_seed(10, world().rank())};
  std::unique_ptr<Trainer<PendulumSac, PointCloudPendulum, CloudReplay>> trainer;
  explicit Run(std::int64_t steps) : sac(config(), PendulumSac::Encoder(init, 2, 0.1), init, 6) {
    sac.set_collective(&world());
    TrainerConfig tc;
    tc.total_steps = steps;
    tc.warmup_steps = 40;
    tc.batch_size = 12;  // 6 per rank on 2 ranks, 4 on 3
    tc.updates_per_step = 0.25;
    tc.eval_episodes = 5;  // over 2 or 3 ranks: parts of 2-3 episodes, and of 1-2
    tc.eval_every = 0;
    tc.log_every = 40;  // the replicas are compared at every log step
    tc.progress = false;
    tc.seed = 17;
    trainer = std::make_unique<Trainer<PendulumSac, PointCloudPendulum, CloudReplay>>(tc, sac, envs, replay,
                                                                                      [] { return PointCloudPendulum(); });
  }
  static SacConfig config() {
    SacConfig c;
    c.shards = 2;
    return c;
  }
};

}  // namespace

TEST_CASE("mpi: the Trainer over ranks resumes bit-identically from its per-rank checkpoint files") {
  const int R = world().size(), r = world().rank();
  const fs::path dir = shared_temp_dir("resume");
  if (r == 0) fs::create_directories(dir);
  world().barrier();
  const fs::path path = dir / "training_state.safetensors";
  Run whole(240);  // 240 global steps: 240 / (2 R) loop steps
  whole.trainer->run();
  {
    Run first(120);
    first.trainer->run();
    first.trainer->save_state(path);
  }
  world().barrier();
  CHECK(fs::exists(Trainer<PendulumSac, PointCloudPendulum, CloudReplay>::rank_path(path, r)));
  const auto mine = io::SafeTensors::load(Trainer<PendulumSac, PointCloudPendulum, CloudReplay>::rank_path(path, r));
  CHECK(mine.metadata().at("ranks") == std::to_string(R));
  const auto names = mine.names();
  const bool has_agent = std::any_of(names.begin(), names.end(), [](const std::string& n) { return n.rfind("agent.", 0) == 0; });
  CHECK(has_agent == (r == 0));  // the agent once, in rank 0's file
  CHECK(mine.contains("replay.counters.oldest"));
  Run second(240);
  second.trainer->load_state(path);
  CHECK(second.trainer->env_steps == 120);
  second.trainer->run();
  CHECK(whole.sac.updates > 10);
  CHECK(second.sac.updates == whole.sac.updates);
  CHECK(replica_hash(second.sac) == replica_hash(whole.sac));
  CHECK(tensors_of(second.sac) == tensors_of(whole.sac));
  // the final evaluation: every rank ran its part, every rank holds the whole result
  REQUIRE(whole.trainer->last_eval.has_value());
  const auto& ev = *whole.trainer->last_eval;
  CHECK(ev.returns.size() == 5);
  for (double ret : ev.returns) CHECK(ret < 0.0);  // every episode ran (a pendulum's return is negative)
  std::vector<std::uint64_t> evals(static_cast<std::size_t>(R));
  std::uint64_t eh = 0;
  for (double ret : ev.returns) {
    std::uint64_t b = 0;
    std::memcpy(&b, &ret, sizeof ret);
    eh = eh * 1000003u ^ b;
  }
  world().allgather(eh, evals);
  for (int k = 1; k < R; ++k) CHECK(evals[static_cast<std::size_t>(k)] == evals[0]);
  CHECK(second.trainer->last_eval->returns == ev.returns);  // and the resumed run evaluates the same
  // the ranks ran different episodes: their environments are elsewhere
  std::vector<std::uint64_t> states(static_cast<std::size_t>(R));
  const float theta = whole.envs.current()[0].observation.state[0];
  std::uint64_t bits = 0;
  std::memcpy(&bits, &theta, sizeof theta);
  world().allgather(bits, states);
  CHECK(states[0] != states[1]);
  // one process (no collective) refuses a rank's file of this checkpoint, and changes nothing
  {
    Rng init(4);
    PendulumSac alone(Run::config(), PendulumSac::Encoder(init, 2, 0.1), init, 6);
    VectorEnv<PointCloudPendulum> envs{std::vector<PointCloudPendulum>(2)};
    CloudReplay replay{2000, 2, std::size_t(1) << 26, 10};
    TrainerConfig tc = whole.trainer->config;
    tc.batch_size = 12;
    Trainer<PendulumSac, PointCloudPendulum, CloudReplay> t(tc, alone, envs, replay, [] { return PointCloudPendulum(); });
    const auto before = replica_hash(alone);
    CHECK_THROWS_WITH_AS(t.load_state(Trainer<PendulumSac, PointCloudPendulum, CloudReplay>::rank_path(path, r)),
                         doctest::Contains(("of " + std::to_string(R) + " ranks").c_str()), IoError);
    CHECK(replica_hash(alone) == before);
    CHECK(t.env_steps == 0);
  }
  world().barrier();
  if (r == 0) fs::remove_all(dir);
}

namespace {

// kill_rank.sh, step 1: train 120 steps with a checkpoint, then on: rank 1 kills itself at once, the others wait
// for it in the next collective until mpirun ends the job
int train_then_die(const fs::path& dir) {
  Run run(120);
  run.trainer->config.checkpoint_dir = dir.string();
  run.trainer->run();  // ends with a checkpoint
  world().barrier();
  run.trainer->config.total_steps = 100000;
  if (world().rank() == 1) std::raise(SIGKILL);
  run.trainer->run();
  return 0;
}

// kill_rank.sh, step 2: the checkpoint resumes at the same world size
int resume(const fs::path& dir) {
  Run run(160);
  run.trainer->load_state(dir / "training_state.safetensors");
  require(run.trainer->env_steps == 120, "resumed at step ", run.trainer->env_steps, ", expected 120");
  run.trainer->run();
  check_replicas(run.sac, world(), "after the resume");
  if (world().rank() == 0) std::printf("resumed at step 120 and trained to %lld\n", static_cast<long long>(run.trainer->env_steps));
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  mpi::Session session(argc, argv);
  mpi::World w;
  g_world = &w;
  try {
    if (argc == 3 && std::strcmp(argv[1], "--train-then-die") == 0) return train_then_die(argv[2]);
    if (argc == 3 && std::strcmp(argv[1], "--resume") == 0) return resume(argv[2]);
  } catch (const std::exception& e) {
    mpi::abort_job("test_mpi", e.what());
  }
  doctest::Context ctx(argc, argv);
  const int mine = ctx.run();
  int worst = 0;
  MPI_Allreduce(&mine, &worst, 1, MPI_INT, MPI_MAX, MPI_COMM_WORLD);
  return worst;
}
