// Training-state checkpoints: N steps, save, load into fresh objects, M steps gives bit-identical parameters,
// optimiser moments and buffers to N + M steps without a break (state-only SAC, and PPRL+Aux with random FPS
// starts, dropout and random masks on the point-cloud pendulum); a child killed in the middle of a save leaves
// the previous checkpoint intact; a checkpoint of another configuration, or a truncated one, is refused
// without changing anything; a damaged one (indices, counts, counters, links, non-finite values, degenerate
// generators, the environments' layout) is refused naming the tensor and changes nothing, and 16 bytes flipped
// anywhere in the replay's data are refused or leave a state that trains safely.
#include <doctest/doctest.h>
#include "temp_path.hpp"

#include <csignal>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <deque>
#include <filesystem>
#include <fstream>
#include <limits>
#include <thread>

#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/trainer.hpp"

using namespace pprl;
using namespace pprl::rl;

namespace {

namespace fs = std::filesystem;

fs::path temp_path(const std::string& name) { return test::unique_temp_path("ckpt_" + name); }

// Every value of the agent's training state, flattened in visiting order (parameters, buffers, the optimisers'
// per-parameter state and steps).
template <class S>
std::vector<double> flatten(S& sac) {
  std::vector<double> out;
  auto add = [&](const std::string&, auto& t) {
    for (Eigen::Index i = 0; i < t.value.size(); ++i) out.push_back(static_cast<double>(t.value.data()[i]));
  };
  sac.for_each_param(add);
  sac.for_each_buffer(add);
  sac.for_each_optimizer([&](const std::string&, auto& opt, auto&&) {
    for (std::size_t k = 0; k < std::decay_t<decltype(opt)>::slot_names.size(); ++k)
      for (const auto& m : opt.slot(k))
        for (Eigen::Index i = 0; i < m.size(); ++i) out.push_back(static_cast<double>(m.data()[i]));
    out.push_back(static_cast<double>(opt.steps()));
  });
  return out;
}

using StateSac = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 32, 32>, MlpHead<nn::ReLU, 32, 32>>;
using StateReplay = ReplayBuffer<0, 3, 1>;

template <class S = StateSac, int MomentumTenths = 9, class Env = Pendulum>
struct StateRunOf {
  Rng init{3};
  S sac{sac_config(), StateEncoder<3>{}, init, 5};
  VectorEnv<Env> envs{std::vector<Env>(2)};
  StateReplay replay{4000, 2, std::size_t(1) << 24, 9};
  Trainer<S, Env, StateReplay> trainer;
  explicit StateRunOf(std::int64_t steps) : trainer(config(steps), sac, envs, replay, [] { return Env(); }) {}
  static SacConfig sac_config() {
    SacConfig c;
    c.momentum = MomentumTenths / 10.0;  // nn::Sgd's (Adam has none)
    return c;
  }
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
using StateRun = StateRunOf<>;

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

TEST_CASE("checkpoint: a run whose learning rates fall on a schedule resumes bit-identically in the middle of it") {
  const auto path = temp_path("schedule.safetensors");
  // the schedule of the 700-step run (450 updates): constant for 90, then down to 0.1; the cut at 400 steps (225
  // updates) is in the fall
  const auto schedule = LrSchedule::linear_decay(StateRun::config(700).planned_updates(), 0.2, 0.1);
  REQUIRE(schedule.end == 450);
  StateRun whole(700), constant(700);
  whole.sac.config.lr_schedule = schedule;
  whole.trainer.run();
  constant.trainer.run();
  {
    StateRun first(400);
    first.sac.config.lr_schedule = schedule;
    first.trainer.run();
    CHECK(first.sac.updates > schedule.begin);
    first.trainer.save_state(path);
  }
  StateRun second(700);
  second.sac.config.lr_schedule = schedule;
  second.trainer.load_state(path);
  second.trainer.run();
  CHECK(second.sac.updates == whole.sac.updates);
  CHECK(flatten(second.sac) == flatten(whole.sac));
  CHECK(flatten(constant.sac) != flatten(whole.sac));  // the schedule changed the run
  fs::remove(path);
}

namespace {
// Copies a training state without the tensors `skip` names, then with those `add` adds (add(st, keep) calls
// keep(name, T{}, shape, values)); the metadata as it was.
template <class Skip, class Add>
void rewrite_state(const fs::path& from, const fs::path& to, Skip&& skip, Add&& add) {
  const auto st = io::SafeTensors::load(from);
  std::deque<std::vector<std::uint8_t>> store;
  std::vector<io::TensorRef> refs;
  auto keep = [&](const std::string& name, auto tag, std::vector<std::int64_t> shape, const auto& values) {
    using T = decltype(tag);
    auto& bytes = store.emplace_back(values.size() * sizeof(T));
    if (!values.empty()) std::memcpy(bytes.data(), values.data(), bytes.size());  // (an empty tensor: no data)
    refs.push_back(io::TensorRef::of<T>(name, std::move(shape), reinterpret_cast<const T*>(bytes.data())));
  };
  for (const auto& name : st.names()) {
    if (skip(name)) continue;
    const auto& info = st.info(name);
    switch (info.dtype) {
      case io::DType::F64: keep(name, double{}, info.shape, st.get<double>(name)); break;
      case io::DType::F32: keep(name, float{}, info.shape, st.get<float>(name)); break;
      case io::DType::I64: keep(name, std::int64_t{}, info.shape, st.get<std::int64_t>(name)); break;
      case io::DType::I32: keep(name, std::int32_t{}, info.shape, st.get<std::int32_t>(name)); break;
      case io::DType::U8: keep(name, std::uint8_t{}, info.shape, st.get<std::uint8_t>(name)); break;
      case io::DType::BOOL: FAIL("a bool tensor in a training state: ", name); break;
    }
  }
  add(st, keep);
  io::save_safetensors(to, refs, st.metadata());
}
// Rewrites a training state in the layout of earlier files: the loop's and the replay's counters each in one
// positional tensor (trainer.counters: steps, episodes, started; replay.counters: oldest, newest, head, slots,
// envs, point capacity) instead of the named ones
void write_legacy_layout(const fs::path& from, const fs::path& to) {
  rewrite_state(
      from, to,
      [](const std::string& name) {
        return (name.rfind("trainer.", 0) == 0 && name != "trainer.debt" && name != "trainer.act_rng") ||
               name.rfind("replay.counters.", 0) == 0;
      },
      [](const io::SafeTensors& st, auto&& keep) {
        auto one = [&](const std::string& n) { return st.get<std::int64_t>(n)[0]; };
        keep("trainer.counters", std::int64_t{}, {3},
             std::vector<std::int64_t>{one("trainer.env_steps"), one("trainer.episodes"), one("trainer.started")});
        std::vector<std::int64_t> rc;
        for (const char* c : {"oldest", "newest", "head", "slots", "envs", "point_capacity"})
          rc.push_back(one(std::string("replay.counters.") + c));
        keep("replay.counters", std::int64_t{}, {6}, rc);
      });
}
}  // namespace

TEST_CASE("checkpoint: a file of the earlier layout (positional counters) still loads, and resumes identically") {
  const auto path = temp_path("named.safetensors"), legacy = temp_path("legacy.safetensors");
  {
    StateRun first(400);
    first.trainer.run();
    first.trainer.save_state(path);
  }
  write_legacy_layout(path, legacy);
  const auto old = io::SafeTensors::load(legacy);
  REQUIRE(old.contains("trainer.counters"));
  REQUIRE_FALSE(old.contains("replay.counters.oldest"));
  StateRun a(700), b(700);
  a.trainer.load_state(path);
  b.trainer.load_state(legacy);
  CHECK(b.trainer.env_steps == 400);
  CHECK(b.trainer.episodes() == a.trainer.episodes());
  CHECK(b.replay.counters() == a.replay.counters());
  a.trainer.run();
  b.trainer.run();
  CHECK(flatten(b.sac) == flatten(a.sac));
  // a file that says it holds the replay but lacks one of its counters is refused, not loaded without it
  const auto missing = temp_path("missing_counter.safetensors");
  rewrite_state(path, missing, [](const std::string& n) { return n == "replay.counters.oldest"; },
                [](const io::SafeTensors&, auto&&) {});
  StateRun c(700);
  CHECK_THROWS_WITH_AS(c.trainer.load_state(missing), doctest::Contains("replay.counters.oldest"), IoError);
  CHECK(c.trainer.env_steps == 0);
  fs::remove(path);
  fs::remove(legacy);
  fs::remove(missing);
}

TEST_CASE("checkpoint: environments saved as named fields; the earlier positional tensor is not read") {
  const auto path = temp_path("named_envs.safetensors"), legacy = temp_path("legacy_envs.safetensors"),
             none = temp_path("no_envs.safetensors");
  {
    StateRun first(400);
    first.trainer.run();
    first.trainer.save_state(path);
  }
  const auto st = io::SafeTensors::load(path);
  // one tensor per field: the vector's, and each environment's own under envs.<i>.
  for (const char* n : {"envs.count", "envs.next_seed", "envs.returns", "envs.lengths", "envs.0.theta",
                        "envs.0.theta_dot", "envs.0.steps", "envs.0.rng", "envs.1.theta", "envs.1.rng"})
    CHECK_MESSAGE(st.contains(n), n);
  CHECK(st.get<std::int64_t>("envs.count")[0] == 2);
  CHECK_FALSE(st.contains("envs.state"));
  // a file with the earlier layout's envs.state (and no named fields) resumes as a file without environments
  auto is_env = [](const std::string& n) { return n.rfind("envs.", 0) == 0; };
  rewrite_state(path, legacy, is_env, [](const io::SafeTensors&, auto&& keep) {
    keep("envs.state", double{}, std::vector<std::int64_t>{3}, std::vector<double>{2.0, 0.0, 1.0});
  });
  rewrite_state(path, none, is_env, [](auto&, auto&&) {});
  StateRun exact(700), from_legacy(700), from_none(700);
  exact.trainer.load_state(path);
  from_legacy.trainer.load_state(legacy);
  from_none.trainer.load_state(none);
  exact.trainer.run();
  from_legacy.trainer.run();
  from_none.trainer.run();
  CHECK(flatten(from_legacy.sac) == flatten(from_none.sac));
  CHECK(flatten(from_legacy.sac) != flatten(exact.sac));  // the environments restarted their episodes
  for (const auto& p : {path, legacy, none}) fs::remove(p);
}

namespace {
// A pendulum whose load_state refuses an angle beyond 100 rad, which its State::read accepts (any finite angle):
// a file that passes every check as it is read and is refused by an environment when it is applied.
struct PickyPendulum : Pendulum {
  void load_state(const State& s) {
    require<IoError>(std::abs(s.dynamics.theta) <= 100.0, "PickyPendulum::load_state: angle ", s.dynamics.theta,
                     " beyond 100 rad");
    Pendulum::load_state(s);
  }
};
static_assert(CheckpointableEnvironment<PickyPendulum>);
using PickyRun = StateRunOf<StateSac, 9, PickyPendulum>;
}  // namespace

TEST_CASE("checkpoint: an environment that refuses its state as it is applied: the replay is put back, nothing changes") {
  const auto good = temp_path("picky_good.safetensors"), bad = temp_path("picky_bad.safetensors");
  {
    PickyRun source(300);
    source.trainer.run();
    source.trainer.save_state(good);
  }
  rewrite_state(good, bad, [](const std::string& n) { return n == "envs.1.theta"; },
                [](const io::SafeTensors&, auto&& keep) {
                  keep("envs.1.theta", double{}, std::vector<std::int64_t>{1}, std::vector<double>{1000.0});
                });
  PickyRun target(200), twin(200);
  target.trainer.run();
  twin.trainer.run();
  const auto stored = target.replay.size();
  CHECK_THROWS_WITH_AS(target.trainer.load_state(bad), doctest::Contains("beyond 100 rad"), IoError);
  CHECK(target.replay.size() == stored);
  CHECK(target.trainer.env_steps == 200);
  // the refused file changed nothing: the target trains on exactly as its twin
  target.trainer.config.total_steps = twin.trainer.config.total_steps = 260;
  target.trainer.run();
  twin.trainer.run();
  CHECK(flatten(target.sac) == flatten(twin.sac));
  // and the good file loads
  CHECK_NOTHROW(target.trainer.load_state(good));
  CHECK(target.trainer.env_steps == 300);
  fs::remove(good);
  fs::remove(bad);
}

// StateWriter and StateReader: every field type round-trips, 64-bit patterns exactly; a reader names the tensor
TEST_CASE("StateWriter / StateReader: named fields round-trip and are checked as they are read") {
  const auto path = temp_path("fields.safetensors");
  TensorArchive ar;
  const StateWriter w(ar, "part.");
  w.real("x", -2.5);
  w.reals("v", std::vector<double>{1.0, 2.0, 3.0});
  w.integer("n", 42);
  w.bits("seed", 0xFEDCBA9876543210ull);
  Rng g(77);
  (void)g.normal();
  w.sub("inner").rng("rng", g.state());
  w.reals("bad", std::vector<double>{0.0, std::nan("")});
  const double grid[3] = {1.0, 2.0, 3.0};
  ar.add<double>("part.grid", {1, 3}, grid);  // three values, but not as a field is written
  ar.save(path, {});
  const auto st = io::SafeTensors::load(path);
  const StateReader r(st, "part.");
  CHECK(r.real("x") == -2.5);
  CHECK(r.reals("v", 3) == std::vector<double>{1.0, 2.0, 3.0});
  CHECK(r.reals("v", -1).size() == 3);
  CHECK(r.integer("n", 0, 100) == 42);
  CHECK(r.bits("seed") == 0xFEDCBA9876543210ull);
  CHECK(r.sub("inner").rng("rng") == g.state());
  CHECK(st.contains("part.inner.rng"));
  CHECK_THROWS_WITH_AS(r.integer("n", 0, 10), doctest::Contains("tensor 'part.n' is 42, outside [0, 10]"), IoError);
  CHECK_THROWS_WITH_AS(r.reals("v", 2), doctest::Contains("tensor 'part.v' has 3 values, expected 2"), IoError);
  CHECK_THROWS_WITH_AS(r.reals("bad", 2), doctest::Contains("tensor 'part.bad' entry 1 is not finite"), IoError);
  CHECK_THROWS_WITH_AS(r.real("n"), doctest::Contains("'part.n' has dtype"), IoError);
  CHECK_THROWS_WITH_AS(r.real("missing"), doctest::Contains("has no tensor 'part.missing'"), IoError);
  CHECK_FALSE(r.has("missing"));
  CHECK_THROWS_WITH_AS(r.reals("grid", 3), doctest::Contains("'part.grid' has 2 dimensions, expected 1"), IoError);
  fs::remove(path);
}

TEST_CASE("the optimiser is Sac's template parameter: an agent with nn::Sgd (momentum) resumes bit-identically") {
  using SgdSac = Sac<StateEncoder<3>, 1, MlpHead<nn::ReLU, 32, 32>, MlpHead<nn::ReLU, 32, 32>, nn::Sgd<float>>;
  const auto path = temp_path("sgd.safetensors");
  StateRunOf<SgdSac> whole(500);
  whole.trainer.run();
  {
    StateRunOf<SgdSac> first(300);
    first.trainer.run();
    first.trainer.save_state(path);
    const auto st = io::SafeTensors::load(path);
    CHECK(st.contains("critic_opt.momentum_buffer.q1.lins.0.weight"));
    CHECK_FALSE(st.contains("critic_opt.exp_avg.q1.lins.0.weight"));
  }
  StateRunOf<SgdSac> second(500);
  second.trainer.load_state(path);
  second.trainer.run();
  CHECK(second.sac.updates == whole.sac.updates);
  CHECK(flatten(second.sac) == flatten(whole.sac));
  StateRunOf<SgdSac> fresh(0);
  CHECK(flatten(fresh.sac) != flatten(whole.sac));
  // without momentum Sgd keeps no buffer, and its checkpoints none: they resume all the same
  {
    const auto plain = temp_path("sgd_plain.safetensors");
    StateRunOf<SgdSac, 0> all(500), first(300), rest(500);
    all.trainer.run();
    first.trainer.run();
    first.trainer.save_state(plain);
    CHECK_FALSE(io::SafeTensors::load(plain).contains("critic_opt.momentum_buffer.q1.lins.0.weight"));
    rest.trainer.load_state(plain);
    rest.trainer.run();
    CHECK(flatten(rest.sac) == flatten(all.sac));
    fs::remove(plain);
  }
  // an Adam agent's file is not an Sgd agent's: refused, nothing changes
  const auto adam_path = temp_path("adam_for_sgd.safetensors");
  {
    StateRun adam(300);
    adam.trainer.run();
    adam.trainer.save_state(adam_path);
  }
  const auto before = flatten(second.sac);
  CHECK_THROWS_WITH_AS(second.trainer.load_state(adam_path), doctest::Contains("momentum_buffer"), IoError);
  CHECK(flatten(second.sac) == before);
  fs::remove(path);
  fs::remove(adam_path);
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

TEST_CASE("overlap_acting: acting beside the learner makes the same updates, reproducibly, and resumes bit-identically") {
  const auto dir = temp_path("overlap");
  auto overlap = [&](auto& run, bool checkpoints) {
    run.trainer.config.overlap_acting = true;
    if (checkpoints) {
      run.trainer.config.checkpoint_dir = dir.string();
      run.trainer.config.checkpoint_every = 60;  // AuxRun: 160 steps of 2 environments
    }
  };
  AuxRun sync(160);
  sync.trainer.run();
  AuxRun a(160), b(160);
  overlap(a, true);
  overlap(b, true);
  a.trainer.run();
  b.trainer.run();
  CHECK(a.sac.updates == sync.sac.updates);  // the same updates, each on a replay one step behind
  CHECK(a.sac.updates > 10);
  CHECK(flatten(a.sac) == flatten(b.sac));   // reproducible
  CHECK(flatten(a.sac) != flatten(sync.sac));  // and another run than the synchronous one
  CHECK(a.trainer.timing().overlapped);
  CHECK(a.trainer.timing().environment > 0.0);
  CHECK(a.trainer.timing().table().find("waiting") != std::string::npos);
  // resumed from the checkpoint at step 60 (the run to 60 ends with the same checkpoint)
  {
    AuxRun first(60);
    overlap(first, true);
    first.trainer.run();
  }
  AuxRun second(160);
  overlap(second, true);
  second.trainer.load_state(dir / "training_state.safetensors");
  CHECK(second.trainer.env_steps == 60);
  second.trainer.run();
  CHECK(second.sac.updates == a.sac.updates);
  CHECK(flatten(second.sac) == flatten(a.sac));
  fs::remove_all(dir);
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
    // whole: the same tensors, and the data after the header as long as theirs (the header's length varies with
    // the step count in the metadata and its padding)
    CHECK(st.names() == good.names());
    const auto diff = static_cast<long long>(fs::file_size(path)) - static_cast<long long>(good_size);
    CHECK(std::llabs(diff) <= 16);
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

namespace {

// A small point-cloud run: a tiny PointNet on the point-cloud pendulum with clouds of 8-12 points, and a memory
// bound with room for about 13 steps of points, so that the point ring has wrapped many times and the bound
// drops slots long before the capacity.
using TinyPointNet = CloudEncoder<encoder::PointNetEncoder<6, 1, nn::NoNorm, 8, 8>, 6>;
using TinySac = Sac<TinyPointNet, 1, MlpHead<nn::ReLU, 8>, MlpHead<nn::ReLU, 8>>;
using SmallRing = ReplayBuffer<6, 1, 1>;

PointCloudPendulum small_pendulum() {
  PointCloudPendulum::Options o;
  o.min_points = 8;
  o.max_points = 12;
  return PointCloudPendulum(o);
}

struct CloudRun {
  Rng init{7};
  TinySac sac{SacConfig{}, TinyPointNet(init, 1), init, 8};
  VectorEnv<PointCloudPendulum> envs{std::vector<PointCloudPendulum>{small_pendulum(), small_pendulum()}};
  SmallRing replay{60, 2, SmallRing::fixed_bytes_per_entry() * 62 + 260 * SmallRing::bytes_per_point(), 12};
  Trainer<TinySac, PointCloudPendulum, SmallRing> trainer;
  explicit CloudRun(std::int64_t steps)
      : trainer(StateRun::config(steps), sac, envs, replay, [] { return small_pendulum(); }) {
    trainer.config.warmup_steps = 40;
    trainer.config.batch_size = 8;
    trainer.config.updates_per_step = 0.25;
    trainer.config.eval_episodes = 1;
  }
};

std::vector<std::uint8_t> read_bytes(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}
void write_bytes(const fs::path& p, const std::vector<std::uint8_t>& b) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(b.data()), static_cast<std::streamsize>(b.size()));
}
// Where a tensor's data begins and ends in the file.
std::pair<std::size_t, std::size_t> data_range(const fs::path& p, const std::string& tensor) {
  const auto bytes = read_bytes(p);
  std::uint64_t n = 0;
  std::memcpy(&n, bytes.data(), 8);
  const auto st = io::SafeTensors::load(p);
  const auto& info = st.info(tensor);
  return {8 + n + info.begin, 8 + n + info.end};
}
// Writes value over entry `index` of a tensor (of an element type of T's size) in the file.
template <class T>
void poke(const fs::path& p, const std::string& tensor, std::size_t index, T value) {
  const auto st = io::SafeTensors::load(p);
  REQUIRE(io::dtype_size(st.info(tensor).dtype) == sizeof(T));
  REQUIRE(static_cast<std::int64_t>(index) < st.info(tensor).numel());
  auto bytes = read_bytes(p);
  std::memcpy(bytes.data() + data_range(p, tensor).first + index * sizeof(T), &value, sizeof(T));
  write_bytes(p, bytes);
}
// Inverts n bytes of the file from an offset.
void flip(const fs::path& p, std::size_t offset, std::size_t n) {
  auto bytes = read_bytes(p);
  REQUIRE(offset + n <= bytes.size());
  for (std::size_t i = 0; i < n; ++i) bytes[offset + i] = static_cast<std::uint8_t>(~bytes[offset + i]);
  write_bytes(p, bytes);
}
// A saved training state's bytes with its seconds of training (a wall-clock, which two equal runs do not share)
// set to 0.
std::vector<std::uint8_t> bytes_without_clock(const fs::path& p) {
  auto b = read_bytes(p);
  const double zero = 0.0;
  std::memcpy(b.data() + data_range(p, "trainer.wall_seconds").first, &zero, sizeof zero);
  return b;
}
// Everything a training state holds, as the bytes of a save (agent, optimisers, generators, replay, environments
// and counters; the seconds of training set to 0): equal snapshots mean an unchanged trainer.
template <class Run>
std::vector<std::uint8_t> snapshot(Run& run, const fs::path& p) {
  run.trainer.save_state(p);
  auto b = bytes_without_clock(p);
  fs::remove(p);
  return b;
}

}  // namespace

TEST_CASE("checkpoint: a damaged training state is refused naming the tensor, and nothing changes") {
  const auto good = temp_path("good_cloud.safetensors"), bad = temp_path("bad_cloud.safetensors"),
             snap = temp_path("snap_cloud.safetensors");
  CloudRun source(404);  // 202 steps of each environment: the episodes that ended at step 200 are still stored
  source.trainer.run();
  source.trainer.save_state(good);
  const auto saved = source.replay.saved();
  const std::int64_t oldest = saved.counters.oldest, newest = saved.counters.newest, T = saved.counters.slots;
  REQUIRE(oldest > 0);
  std::size_t ended = 0, running = 0;
  bool found_ended = false, found_running = false;
  for (std::int64_t t = oldest; t < newest; ++t)
    for (int e = 0; e < 2; ++e) {
      const auto i = static_cast<std::size_t>((t % T) * 2 + e);
      if ((saved.flags[i] & 3) && !found_ended) ended = i, found_ended = true;
      if (!(saved.flags[i] & 3) && !found_running) running = i, found_running = true;
    }
  REQUIRE(found_ended);
  REQUIRE(found_running);
  std::string first_param, first_exp_avg_sq;
  source.sac.for_each_param([&](const std::string& name, auto&) {
    if (first_param.empty()) first_param = "agent." + name;
  });
  source.sac.for_each_optimizer([&](const std::string& oname, auto&, auto&& visit) {
    visit([&](const std::string& pname, auto&) {
      if (first_exp_avg_sq.empty()) first_exp_avg_sq = oname + ".exp_avg_sq." + pname;
    });
  });

  // the target has trained on its own; a twin trains the same way and never sees the damaged files
  CloudRun target(100), twin(100);
  target.trainer.run();
  twin.trainer.run();
  const auto before = snapshot(target, snap);
  int refused = 0;
  auto refuse = [&](const std::string& what, const std::string& needle, auto&& damage) {
    INFO(what);
    fs::copy_file(good, bad, fs::copy_options::overwrite_existing);
    damage(bad);
    CHECK_THROWS_WITH_AS(target.trainer.load_state(bad), doctest::Contains(needle.c_str()), IoError);
    CHECK(snapshot(target, snap) == before);
    ++refused;
  };
  const double nan = std::nan("");
  // the replay buffer's indices, counts, counters, links and values
  refuse("an out-of-range start", "replay tensor 'obs_start'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "replay.obs_start", running, 1000000);
  });
  refuse("a negative count", "replay tensor 'obs_count'", [&](const fs::path& p) {
    poke<std::int32_t>(p, "replay.obs_count", running, -5);
  });
  refuse("a final count past the stored points", "replay tensor 'final_start'", [&](const fs::path& p) {
    poke<std::int32_t>(p, "replay.final_count", ended, 100000);
  });
  refuse("counters that disagree with the arrays", "replay tensor 'obs_start'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "replay.counters.newest", 0, newest + 1);
  });
  // every counter with all its bits flipped (a negative time or head, another configuration): refused by name
  for (const char* c : {"oldest", "newest", "head", "slots", "envs", "point_capacity"}) {
    const std::string name = std::string("replay.counters.") + c;
    refuse(name.c_str(), "'counters." + std::string(c) + "'", [&](const fs::path& p) {
      const auto v = io::SafeTensors::load(p).get<std::int64_t>(name)[0];
      poke<std::int64_t>(p, name, 0, ~v);
    });
  }
  refuse("a missing final observation's flag", "replay tensor 'final_start'", [&](const fs::path& p) {
    poke<std::uint8_t>(p, "replay.flags", ended, 0);
  });
  refuse("a non-finite state", "replay tensor 'states'", [&](const fs::path& p) {
    poke<float>(p, "replay.states", 3, std::nanf(""));
  });
  refuse("a non-finite coordinate", "replay tensor 'xyz'", [&](const fs::path& p) {
    poke<float>(p, "replay.xyz", 4, std::numeric_limits<float>::infinity());
  });
  // generators: the all-zero xoshiro state is degenerate
  for (const std::string rng : {"replay.rng", "trainer.act_rng", "rng.update_rng"})
    refuse("a zero generator state", "'" + rng + "' holds the all-zero generator state", [&](const fs::path& p) {
      for (std::size_t k = 0; k < 4; ++k) poke<std::int64_t>(p, rng, k, 0);
    });
  refuse("a cached-draw flag other than 0 or 1", "'trainer.act_rng' entry 5", [&](const fs::path& p) {
    poke<std::int64_t>(p, "trainer.act_rng", 5, 77);
  });
  // the trainer's counters
  refuse("a debt of several updates", "'trainer.debt'", [&](const fs::path& p) { poke<double>(p, "trainer.debt", 0, 3.0); });
  refuse("a non-finite debt", "'trainer.debt'", [&](const fs::path& p) { poke<double>(p, "trainer.debt", 0, nan); });
  refuse("negative steps", "'trainer.env_steps'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "trainer.env_steps", 0, -1);
  });
  refuse("a started flag of 7", "'trainer.started'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "trainer.started", 0, 7);
  });
  refuse("a reversed range of demonstrations", "'trainer.demo_transitions' is [9, 0]", [&](const fs::path& p) {
    poke<std::int64_t>(p, "trainer.demo_transitions", 0, 9);
  });
  // the agent
  refuse("a non-finite parameter", "'" + first_param + "'", [&](const fs::path& p) { poke<float>(p, first_param, 0, std::nanf("")); });
  refuse("a negative second moment", "'" + first_exp_avg_sq + "'", [&](const fs::path& p) {
    poke<float>(p, first_exp_avg_sq, 1, -1.0f);
  });
  refuse("a negative optimiser step", "'critic_opt.step'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "critic_opt.step", 0, -1);
  });
  refuse("a near-overflow update count", "'agent.updates'", [&](const fs::path& p) {
    poke<std::int64_t>(p, "agent.updates", 0, std::numeric_limits<std::int64_t>::max());
  });
  // the environments' named states: the vector's fields, then each environment's own (envs.<i>.<field>)
  refuse("another number of environments", "'envs.count' is 3 environments, this vector has 2",
         [&](const fs::path& p) { poke<std::int64_t>(p, "envs.count", 0, 3); });
  refuse("a negative episode length", "'envs.lengths' entry 1 is -1", [&](const fs::path& p) {
    poke<std::int64_t>(p, "envs.lengths", 1, -1);
  });
  refuse("a non-finite running return", "'envs.returns' entry 0 is not finite", [&](const fs::path& p) {
    poke<double>(p, "envs.returns", 0, nan);
  });
  refuse("a non-finite angle", "'envs.1.theta' is not finite", [&](const fs::path& p) {
    poke<double>(p, "envs.1.theta", 0, nan);
  });
  refuse("a negative step count", "'envs.0.steps' is -5", [&](const fs::path& p) {
    poke<std::int64_t>(p, "envs.0.steps", 0, -5);
  });
  refuse("a non-finite camera rotation", "'envs.1.camera_rotation' entry 4 is not finite", [&](const fs::path& p) {
    poke<double>(p, "envs.1.camera_rotation", 4, nan);
  });
  // an environment's degenerate generator is refused when it is read, before anything changes
  refuse("a zero generator state of an environment", "'envs.0.rng' holds the all-zero generator state",
         [&](const fs::path& p) {
           for (std::size_t k = 0; k < 4; ++k) poke<std::int64_t>(p, "envs.0.rng", k, 0);
         });
  // a field missing, or of another size
  refuse("an environment's field missing", "has no tensor 'envs.1.camera_offset'", [&](const fs::path& p) {
    rewrite_state(p, p, [](const std::string& n) { return n == "envs.1.camera_offset"; }, [](auto&, auto&&) {});
  });
  refuse("a camera offset of 4 values", "'envs.0.camera_offset' has 4 values, expected 3", [&](const fs::path& p) {
    rewrite_state(p, p, [](const std::string& n) { return n == "envs.0.camera_offset"; },
                  [](const io::SafeTensors&, auto&& keep) {
                    keep("envs.0.camera_offset", double{}, std::vector<std::int64_t>{4}, std::vector<double>(4, 0.0));
                  });
  });
  refuse("a negative time of training", "'trainer.wall_seconds' is -1", [&](const fs::path& p) {
    poke<double>(p, "trainer.wall_seconds", 0, -1.0);
  });
  refuse("a non-finite time of training", "'trainer.wall_seconds' is nan", [&](const fs::path& p) {
    poke<double>(p, "trainer.wall_seconds", 0, nan);
  });
  CHECK(refused == 37);

  // the refused files changed nothing: the target trains on exactly as its twin
  target.trainer.config.total_steps = twin.trainer.config.total_steps = 140;
  target.trainer.run();
  twin.trainer.run();
  CHECK(flatten(target.sac) == flatten(twin.sac));
  CHECK(snapshot(target, snap) == snapshot(twin, snap));

  // and the valid state still loads (saving it again gives the same bytes) and resumes as the original
  target.trainer.load_state(good);
  CHECK(snapshot(target, snap) == bytes_without_clock(good));
  target.trainer.config.total_steps = source.trainer.config.total_steps = 440;
  target.trainer.run();
  source.trainer.run();
  CHECK(flatten(target.sac) == flatten(source.sac));
  for (const auto& p : {good, bad}) fs::remove(p);
}

TEST_CASE("checkpoint: 16 flipped bytes in the replay's data are refused, or what loads trains safely") {
  const auto good = temp_path("flip_good.safetensors"), bad = temp_path("flip_bad.safetensors");
  {
    CloudRun source(404);
    source.trainer.run();
    source.trainer.save_state(good);
  }
  // the scenario: 16 bytes inverted in the middle of the observations' offsets (a disk or copy error)
  const auto [begin, end] = data_range(good, "replay.obs_start");
  fs::copy_file(good, bad, fs::copy_options::overwrite_existing);
  flip(bad, begin + (end - begin) / 2, 16);
  {
    CloudRun resumed(420);
    CHECK_THROWS_WITH_AS(resumed.trainer.load_state(bad), doctest::Contains("replay tensor 'obs_start'"), IoError);
  }
  // 16 bytes inverted at offsets all over the replay's tensors: a window inside a tensor of indices, counts,
  // flags or counters is always refused; one in float values may load (finite values), and then training on it
  // runs (the sanitizer builds check that it reads nothing out of bounds)
  const std::vector<std::string> indices = {"replay.flags", "replay.obs_start", "replay.obs_count", "replay.final_start",
                                            "replay.final_count"};  // (the counters: one value each, above)
  const std::vector<std::string> values = {"replay.states", "replay.final_states", "replay.actions", "replay.rewards",
                                           "replay.xyz", "replay.colour", "replay.rng"};
  int windows = 0, index_windows = 0, index_refused = 0, loaded = 0, trained = 0;
  for (const bool is_index : {true, false})
    for (const auto& name : is_index ? indices : values) {
      const auto [b, e] = data_range(good, name);
      for (std::size_t off = b; off + 16 <= e; off += 41) {
        fs::copy_file(good, bad, fs::copy_options::overwrite_existing);
        flip(bad, off, 16);
        ++windows;
        index_windows += is_index;
        CloudRun resumed(404);
        try {
          resumed.trainer.load_state(bad);
        } catch (const IoError&) {
          index_refused += is_index;
          continue;
        }
        ++loaded;
        CHECK_FALSE(is_index);
        resumed.trainer.config.total_steps = resumed.trainer.env_steps + 8;
        try {
          resumed.trainer.run();
          ++trained;
        } catch (const pprl::Error& err) {  // huge finite values may drive the policy to non-finite actions
          MESSAGE("window at ", off - b, " of ", name, ": training stopped with: ", err.what());
        }
      }
    }
  CHECK(index_windows > 20);
  CHECK(index_refused == index_windows);
  CHECK(loaded > 0);
  MESSAGE(windows, " windows: ", index_windows, " in indices (all refused), ", loaded, " loaded, ", trained,
          " of them trained on");
  for (const auto& p : {good, bad}) fs::remove(p);
}
