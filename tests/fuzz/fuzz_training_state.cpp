// libFuzzer target: arbitrary bytes as a training state, given to Trainer::load_state (the agent and its Adam
// state, every generator, the replay buffer of point clouds, the environments and the trainer's counters) of a
// small point-cloud run that has loaded a valid state first. load_state must accept the bytes or throw a
// pprl::Error; a refused file must leave the trainer exactly as it was (its save gives the same bytes as
// before). A state that loads trains a few environment steps with SAC updates and an evaluation (any pprl::Error
// is fine there: damaged but finite values may drive the policy to non-finite actions); the replay buffer must
// then still pass its own check, and the trainer's save must load again (where the agent's values are still
// finite). A crash, a sanitizer report, any other exception or a broken property is a bug in pprl.
// Built and run by scripts/fuzz.sh (with -max_len from tests/fuzz/fuzz_training_state.max_len); the seeds in
// tests/fuzz/corpus/fuzz_training_state/ are written by this file built as a program:
//
//   clang++ -std=c++20 -O1 -DPPRL_FUZZ_WRITE_SEEDS -Iinclude -isystem /usr/include/eigen3 \
//       tests/fuzz/fuzz_training_state.cpp -o /tmp/write_seeds && /tmp/write_seeds tests/fuzz/corpus/fuzz_training_state
//
// (a valid state of the run below, one saved before training started, and damaged variants: the 16
// flipped bytes in the observations' offsets, a zero generator state, counters that disagree with the arrays,
// a non-finite state, a non-finite environment field). Regenerate them whenever the run's configuration or the
// checkpoint format changes.
#include <unistd.h>

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "pprl/encoder/pointnet.hpp"
#include "pprl/rl/envs/pendulum.hpp"
#include "pprl/rl/trainer.hpp"

namespace {

namespace fs = std::filesystem;
using namespace pprl;
using namespace pprl::rl;

// The smallest point-cloud agent: a PointNet of widths 8, 8 and heads of 8 units, on the point-cloud pendulum with
// clouds of 8-12 points; two environments; a memory bound with room for about 13 steps of points (the ring wraps
// many times and the bound drops slots before the capacity of 60 transitions).
using Encoder = CloudEncoder<encoder::PointNetEncoder<6, 1, nn::NoNorm, 8, 8>, 6>;
using Agent = Sac<Encoder, 1, MlpHead<nn::ReLU, 8>, MlpHead<nn::ReLU, 8>>;
using Replay = ReplayBuffer<6, 1, 1>;

PointCloudPendulum small_pendulum() {
  PointCloudPendulum::Options o;
  o.min_points = 8;
  o.max_points = 12;
  return PointCloudPendulum(o);
}

TrainerConfig config(std::int64_t steps) {
  TrainerConfig tc;
  tc.total_steps = steps;
  tc.warmup_steps = 40;
  tc.warmup_mode = ActMode::fixed_std;
  tc.batch_size = 8;
  tc.updates_per_step = 0.5;
  tc.eval_every = 0;
  tc.eval_episodes = 1;
  tc.progress = false;
  tc.seed = 3;
  return tc;
}

struct Run {
  Rng init{7};
  Agent agent{SacConfig{}, Encoder(init, 1), init, 8};
  VectorEnv<PointCloudPendulum> envs{std::vector<PointCloudPendulum>{small_pendulum(), small_pendulum()}};
  Replay replay{60, 2, Replay::fixed_bytes_per_entry() * 62 + 260 * Replay::bytes_per_point(), 12};
  Trainer<Agent, PointCloudPendulum, Replay> trainer;
  explicit Run(std::int64_t steps) : trainer(config(steps), agent, envs, replay, [] { return small_pendulum(); }) {}
};

std::vector<std::uint8_t> read_bytes(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}
void write_bytes(const fs::path& p, const std::uint8_t* data, std::size_t size) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
}

// The state of a run of 404 environment steps (the episodes that ended at step 200 are still in the replay).
void write_valid_state(const fs::path& p) {
  Run r(404);
  r.trainer.run();
  r.trainer.save_state(p);
}

#ifndef PPRL_FUZZ_WRITE_SEEDS
bool agent_finite(Agent& a) {
  bool ok = true;
  auto check = [&](const std::string&, auto& t) {
    for (Eigen::Index i = 0; i < t.value.size(); ++i) ok = ok && std::isfinite(t.value.data()[i]);
  };
  a.for_each_param(check);
  a.for_each_buffer(check);
  a.for_each_optimizer([&](const std::string&, auto& opt, auto&&) {
    for (const auto* ms : {&opt.first_moments(), &opt.second_moments()})
      for (const auto& m : *ms)
        for (Eigen::Index i = 0; i < m.size(); ++i) ok = ok && std::isfinite(m.data()[i]);
  });
  return ok;
}

// The files of one iteration (the baseline state, the input, a save), named by the process id, in memory where
// there is a tmpfs (a save flushes its file to the disk, which would take most of an iteration's time on a disk),
// removed when the iteration ends.
struct Files {
  fs::path baseline, input, save;
  Files() {
    std::error_code ec;
    const auto dir = fs::is_directory("/dev/shm", ec) ? fs::path("/dev/shm") : fs::temp_directory_path();
    const std::string tag = "pprl_fuzz_training_state_" + std::to_string(::getpid());
    baseline = dir / (tag + "_baseline.safetensors");
    input = dir / (tag + "_input.safetensors");
    save = dir / (tag + "_save.safetensors");
  }
  Files(const Files&) = delete;
  Files& operator=(const Files&) = delete;
  ~Files() {
    std::error_code ec;
    for (const auto* f : {&baseline, &input, &save}) fs::remove(*f, ec);
  }
};
// The baseline: the valid state of the run below, made once.
const std::vector<std::uint8_t>& baseline_bytes() {
  static const std::vector<std::uint8_t> bytes = [] {
    Files f;
    write_valid_state(f.baseline);
    return read_bytes(f.baseline);
  }();
  return bytes;
}
#endif

}  // namespace

#ifdef PPRL_FUZZ_WRITE_SEEDS
// Writes the seed corpus into the folder given as the argument.
int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s CORPUS_DIR\n", argv[0]);
    return 2;
  }
  const fs::path dir = argv[1];
  fs::create_directories(dir);
  const fs::path valid = dir / "valid.safetensors";
  write_valid_state(valid);
  {
    Run fresh(0);  // saved before start(): no environments' state, the replay buffer not started
    fresh.trainer.save_state(dir / "valid_not_started.safetensors");
  }
  const auto good = read_bytes(valid);
  std::uint64_t header = 0;
  std::memcpy(&header, good.data(), 8);
  const auto st = io::SafeTensors::load(valid);
  auto variant = [&](const std::string& name, const std::string& tensor, auto&& damage) {
    auto bytes = good;
    const auto& info = st.info(tensor);
    damage(bytes.data() + 8 + header + info.begin, info.end - info.begin);
    write_bytes(dir / name, bytes.data(), bytes.size());
  };
  variant("flipped_obs_start.safetensors", "replay.obs_start", [](std::uint8_t* p, std::size_t n) {
    for (std::size_t i = n / 2; i < n / 2 + 16; ++i) p[i] = static_cast<std::uint8_t>(~p[i]);
  });
  variant("zero_replay_rng.safetensors", "replay.rng", [](std::uint8_t* p, std::size_t) { std::memset(p, 0, 32); });
  variant("counters_past_arrays.safetensors", "replay.counters.newest", [](std::uint8_t* p, std::size_t) {
    std::int64_t newest = 0;
    std::memcpy(&newest, p, 8);
    ++newest;
    std::memcpy(p, &newest, 8);
  });
  variant("nan_state.safetensors", "replay.states", [](std::uint8_t* p, std::size_t) {
    const float nan = std::nanf("");
    std::memcpy(p + 4, &nan, 4);
  });
  variant("nan_env_rotation.safetensors", "envs.1.camera_rotation", [](std::uint8_t* p, std::size_t) {
    const double nan = std::nan("");
    std::memcpy(p + 8 * 4, &nan, 8);
  });
  for (const auto& e : fs::directory_iterator(dir))
    std::printf("%s: %llu bytes\n", e.path().filename().c_str(), static_cast<unsigned long long>(fs::file_size(e.path())));
  return 0;
}
#else
extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const auto& baseline = baseline_bytes();
  const Files f;
  write_bytes(f.baseline, baseline.data(), baseline.size());
  write_bytes(f.input, data, size);
  Run r(0);
  r.trainer.load_state(f.baseline);
  try {
    r.trainer.load_state(f.input);
  } catch (const pprl::Error&) {
    // refused: nothing may have changed (the baseline saved again gives the same bytes)
    r.trainer.save_state(f.save);
    if (read_bytes(f.save) != baseline) __builtin_trap();
    return 0;
  }
  // loaded: train a few steps (3 of each environment, with updates), then the buffer must still be consistent and
  // the state must load again
  r.trainer.config.total_steps = r.trainer.env_steps + 6;
  bool trained = true;
  try {
    r.trainer.run();
  } catch (const pprl::Error&) {
    trained = false;
  }
  try {
    r.replay.check(r.replay.saved(), "after training");
  } catch (const pprl::Error&) {
    __builtin_trap();
  }
  r.trainer.save_state(f.save);
  Run again(0);
  try {
    again.trainer.load_state(f.save);
  } catch (const pprl::Error&) {
    if (trained && agent_finite(r.agent)) __builtin_trap();  // a state the trainer wrote must load
  }
  return 0;
}
#endif
