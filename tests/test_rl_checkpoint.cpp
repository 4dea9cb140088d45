// Training-state checkpoints: N steps, save, load into fresh objects, M steps gives bit-identical parameters,
// optimiser moments and buffers to N + M steps without a break (state-only SAC, and PPRL+Aux with random FPS
// starts, dropout and random masks on the point-cloud pendulum); a child killed in the middle of a save leaves
// the previous checkpoint intact; a checkpoint of another configuration, or a truncated one, is refused
// without changing anything.
#include <doctest/doctest.h>
#include "temp_path.hpp"

#include <csignal>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <thread>

#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/trainer.hpp"

using namespace pprl;
using namespace pprl::rl;

namespace {

namespace fs = std::filesystem;

fs::path temp_path(const std::string& name) { return test::unique_temp_path("ckpt_" + name); }

// Every value of the agent's training state, flattened in visiting order (parameters, buffers, Adam moments).
template <class S>
std::vector<double> flatten(S& sac) {
  std::vector<double> out;
  auto add = [&](const std::string&, auto& t) {
    for (Eigen::Index i = 0; i < t.value.size(); ++i) out.push_back(static_cast<double>(t.value.data()[i]));
  };
  sac.for_each_param(add);
  sac.for_each_buffer(add);
  sac.for_each_optimizer([&](const std::string&, auto& opt, auto&&) {
    for (const auto& m : opt.first_moments())
      for (Eigen::Index i = 0; i < m.size(); ++i) out.push_back(static_cast<double>(m.data()[i]));
    for (const auto& m : opt.second_moments())
      for (Eigen::Index i = 0; i < m.size(); ++i) out.push_back(static_cast<double>(m.data()[i]));
    out.push_back(static_cast<double>(opt.steps()));
  });
  return out;
}

using StateSac = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 32, 32>, MlpHead<nn::ReLU, 32, 32>>;
using StateReplay = ReplayBuffer<0, 3, 1>;

struct StateRun {
  Rng init{3};
  StateSac sac{SacConfig{}, StateEncoder<3>{}, init, 5};
  VectorEnv<Pendulum> envs{std::vector<Pendulum>(2)};
  StateReplay replay{4000, 2, std::size_t(1) << 24, 9};
  Trainer<StateSac, Pendulum, StateReplay> trainer;
  explicit StateRun(std::int64_t steps) : trainer(config(steps), sac, envs, replay, [] { return Pendulum(); }) {}
  static TrainerConfig config(std::int64_t steps) {
    TrainerConfig tc;
    tc.total_steps = steps;
    tc.warmup_steps = 100;
    tc.warmup_mode = ActMode::fixed_std;
    tc.batch_size = 32;
    tc.updates_per_step = 0.75;  // fractional: the carried-over debt is part of the state
    tc.eval_episodes = 2;
    tc.eval_every = 0;
    tc.progress = false;
    tc.seed = 17;
    return tc;
  }
};

// PPRL+Aux on the point-cloud pendulum, tiny widths: random FPS starts, dropout 0.1, random masks.
using TinyPatch = encoder::PointPatchEncoder<encoder::FarthestPointSampler<encoder::Ratio<1, 8>, encoder::RandomStart>,
                                             encoder::KnnGrouper<8>, encoder::MiniPointNet<6, 16, float, 8, 16, 32>,
                                             encoder::Transformer<16, 1, 2, 2>, nn::SequencePooling<16>, 1,
                                             encoder::ReferencePadding<-1>>;
using AuxEnc = AuxCloudEncoder<aux::AuxPointPatchEncoder<TinyPatch, 1>, 6>;
using AuxSac = Sac<AuxEnc, 1, MlpHead<nn::ELU, 16>, MlpHead<nn::ELU, 16>>;
using CloudReplay = ReplayBuffer<6, 1, 1>;

struct AuxRun {
  Rng init{4};
  AuxSac sac{SacConfig{}, AuxEnc(init, 2, 0.1), init, 6};
  VectorEnv<PointCloudPendulum> envs{std::vector<PointCloudPendulum>(2)};
  CloudReplay replay{2000, 2, std::size_t(1) << 26, 10};
  Trainer<AuxSac, PointCloudPendulum, CloudReplay> trainer;
  explicit AuxRun(std::int64_t steps)
      : trainer(StateRun::config(steps), sac, envs, replay, [] { return PointCloudPendulum(); }) {
    trainer.config.batch_size = 8;
    trainer.config.updates_per_step = 0.25;
    trainer.config.warmup_steps = 40;
  }
};

}  // namespace

TEST_CASE("checkpoint: N steps, save, load, M steps is bit-identical to N + M steps (state-only SAC)") {
  const auto path = temp_path("state.safetensors");
  StateRun whole(700);
  whole.trainer.run();
  {
    StateRun first(400);
    first.trainer.run();  // ends with an evaluation, which must not perturb training
    first.trainer.save_state(path);
  }
  StateRun second(700);
  second.trainer.load_state(path);
  CHECK(second.trainer.env_steps == 400);
  second.trainer.run();
  CHECK(second.sac.updates == whole.sac.updates);
  CHECK(flatten(second.sac) == flatten(whole.sac));
  // and the parameters did move
  StateRun fresh(0);
  CHECK(flatten(fresh.sac) != flatten(whole.sac));
  fs::remove(path);
}

TEST_CASE("checkpoint: bit-identical resume with PPRL+Aux (FPS starts, dropout, masks, BatchNorm statistics)") {
  const auto path = temp_path("aux.safetensors");
  AuxRun whole(160);
  whole.trainer.run();
  {
    AuxRun first(100);
    first.trainer.run();
    first.trainer.save_state(path);
  }
  AuxRun second(160);
  second.trainer.load_state(path);
  second.trainer.run();
  CHECK(second.sac.updates == whole.sac.updates);
  CHECK(whole.sac.updates > 10);
  CHECK(flatten(second.sac) == flatten(whole.sac));
  fs::remove(path);
}

TEST_CASE("checkpoint: a checkpoint of another configuration or a truncated file is refused, nothing changes") {
  const auto path = temp_path("other.safetensors");
  StateRun a(300);
  a.trainer.run();
  a.trainer.save_state(path);
  // another head width
  using Wide = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 64, 32>, MlpHead<nn::ReLU, 32, 32>>;
  Rng init(1);
  Wide wide(SacConfig{}, StateEncoder<3>{}, init, 1);
  VectorEnv<Pendulum> envs{std::vector<Pendulum>(2)};
  StateReplay replay(4000, 2, std::size_t(1) << 24, 9);
  Trainer<Wide, Pendulum, StateReplay> t(StateRun::config(300), wide, envs, replay, [] { return Pendulum(); });
  const auto before = flatten(wide);
  CHECK_THROWS_WITH_AS(t.load_state(path), doctest::Contains("actor.lins.0.weight"), IoError);
  CHECK(flatten(wide) == before);
  // a buffer of another size
  StateRun b(300);
  StateReplay small(1000, 2, std::size_t(1) << 24, 9);
  Trainer<StateSac, Pendulum, StateReplay> tb(StateRun::config(300), b.sac, b.envs, small, [] { return Pendulum(); });
  const auto before_b = flatten(b.sac);
  CHECK_THROWS_AS(tb.load_state(path), IoError);
  CHECK(flatten(b.sac) == before_b);
  // truncated
  const auto size = fs::file_size(path);
  fs::resize_file(path, size / 2);
  StateRun c(300);
  CHECK_THROWS_AS(c.trainer.load_state(path), IoError);
  fs::remove(path);
}

TEST_CASE("checkpoint: a child killed in the middle of a save leaves the previous checkpoint intact") {
  const auto path = temp_path("killed.safetensors");
  // a checkpoint of a few tens of MB, so that a save takes long enough to be interrupted
  using Big = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 768, 768>, MlpHead<nn::ReLU, 768, 768>>;
  Rng init(2);
  Big big(SacConfig{}, StateEncoder<3>{}, init, 1);
  VectorEnv<Pendulum> envs{std::vector<Pendulum>(1)};
  StateReplay replay(1000, 1, std::size_t(1) << 24, 9);
  Trainer<Big, Pendulum, StateReplay> t(StateRun::config(0), big, envs, replay, [] { return Pendulum(); });
  t.save_state(path);
  const auto good_size = fs::file_size(path);
  const auto good = io::SafeTensors::load(path);
  CHECK(good.metadata().at("env_steps") == "0");
  int interrupted = 0;
  for (int attempt = 0; attempt < 6; ++attempt) {
    const pid_t pid = fork();
    REQUIRE(pid >= 0);
    if (pid == 0) {
      t.env_steps = 1000 + attempt;  // a different checkpoint, saved over and over until killed
      for (;;) t.save_state(path);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(5 + 80 * attempt));
    kill(pid, SIGKILL);
    int status = 0;
    waitpid(pid, &status, 0);
    CHECK(WIFSIGNALED(status));
    // the file is always a complete checkpoint: the old one or one of the child's finished saves
    const auto st = io::SafeTensors::load(path);
    const auto steps = std::stoll(st.metadata().at("env_steps"));
    CHECK((steps == 0 || (steps >= 1000 && steps <= 1000 + attempt)));
    CHECK(fs::file_size(path) == good_size);
    if (steps == 0) ++interrupted;
    // temporary files of interrupted saves are left beside it, never in its place
  }
  MESSAGE(interrupted, " of 6 kills left the first checkpoint in place");
  for (const auto& e : fs::directory_iterator(path.parent_path()))
    if (e.path().filename().string().rfind(path.filename().string(), 0) == 0) fs::remove(e.path());
}

namespace {
// A pendulum whose state cannot be saved: a resumed run restarts its episodes.
class PlainPendulum {
 public:
  using Obs = Pendulum::Obs;
  static constexpr int action_dim = 1;
  Obs reset(std::uint64_t seed) { return p_.reset(seed); }
  StepResult<Obs> step(std::span<const float> a) { return p_.step(a); }

 private:
  Pendulum p_;
};
static_assert(Environment<PlainPendulum> && !CheckpointableEnvironment<PlainPendulum>);
}  // namespace

TEST_CASE("checkpoint: environments that cannot be saved restart their episodes; the replay marks the cut") {
  const auto path = temp_path("plain.safetensors");
  using T = Trainer<StateSac, PlainPendulum, StateReplay>;
  std::vector<Pendulum::Obs> before;
  {
    Rng init(3);
    StateSac sac(SacConfig{}, StateEncoder<3>{}, init, 5);
    VectorEnv<PlainPendulum> envs(std::vector<PlainPendulum>(2));
    StateReplay replay(4000, 2, std::size_t(1) << 24, 9);
    T t(StateRun::config(150), sac, envs, replay, [] { return PlainPendulum(); });
    t.run();
    before = replay.newest_observations();
    t.save_state(path);
  }
  Rng init(3);
  StateSac sac(SacConfig{}, StateEncoder<3>{}, init, 5);
  VectorEnv<PlainPendulum> envs(std::vector<PlainPendulum>(2));
  StateReplay replay(4000, 2, std::size_t(1) << 24, 9);
  T t(StateRun::config(250), sac, envs, replay, [] { return PlainPendulum(); });
  t.load_state(path);
  CHECK(replay.size() == 150);  // 75 steps of 2 environments
  t.run();
  CHECK(replay.size() == 250);
  // the last step before the cut is truncated, and its next observation is the observation the run stopped in
  const std::int64_t idx[2] = {74 * 2 + 0, 74 * 2 + 1};
  StateReplay::Batch b;
  replay.gather(idx, b);
  for (int e = 0; e < 2; ++e) {
    CHECK(b.truncated(e, 0) == 1.0f);
    for (int k = 0; k < 3; ++k) CHECK(b.next_obs.states(e, k) == before[static_cast<std::size_t>(e)].state[static_cast<std::size_t>(k)]);
  }
  // and the step after the cut starts from a new episode's first observation
  const std::int64_t after[1] = {75 * 2};
  replay.gather(after, b);
  CHECK(b.obs.states(0, 2) != before[0].state[2]);
  fs::remove(path);
}
