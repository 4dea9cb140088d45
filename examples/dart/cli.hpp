#pragma once
// What the DART programs (train, evaluate, look, bench_mpi) share on their command lines: the options that say
// which task and environment (--task, --camera, --max-points, --frame, --geometry), the encoder (--encoder) and
// the matmul precision (--precision), each defined once with its choices and checks; parsing (a bad value names
// its option); a run folder's files and its default name; and the run's settings (RunSettings), which train
// writes into policy.safetensors' metadata (run.*) and evaluate reads back to rebuild the agent and the
// environment.
#include <cstdint>
#include <exception>
#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "tasks.hpp"

namespace pprl::dart_env::cli {

/// Parses the command line. Returns nothing to go on, or the code the program ends with: 0 after --help (the
/// usage printed), CLI11's non-zero code for a bad command line (its message, which names the option, printed;
/// 105 for a value its check refuses).
std::optional<int> parse(CLI::App& app, int argc, char** argv);

/// A program's last word on an error: "PROGRAM: what" on stderr; returns 1, the code to end with.
int fail(const char* program, const std::exception& e);

/// The environment as a command line gives it. Each program adds the options it takes (with the defaults set
/// in the fields before, as evaluate does for geometry) and builds the EnvOptions from them.
struct EnvArgs {
  std::string task = "reach", frame = "base", geometry = "train", control = "joint_velocity";
  int camera = 48;      ///< pixels per side
  int max_points = 0;   ///< 0: the task's default (default_max_points)

  /// --task: a registered task or alias.
  CLI::Option* add_task(CLI::App& app, const std::string& help = "a registered task: reach, push, open_drawer, reach_wam, ...");
  /// --camera PIXELS: 1 to 1024.
  CLI::Option* add_camera(CLI::App& app, const std::string& help = "camera resolution (pixels per side)");
  /// --max-points N: 0 (the task's) or more.
  CLI::Option* add_max_points(CLI::App& app, const std::string& help = "scene points kept (default: the task's)");
  /// --frame world|base|camera.
  CLI::Option* add_frame(CLI::App& app, const std::string& help = "world, base or camera");
  /// --control joint_velocity|tip_velocity|joint_position (or joint, tip, position).
  CLI::Option* add_control(CLI::App& app,
                           const std::string& help = "what an action commands: joint_velocity, tip_velocity or joint_position");
  /// --geometry train|held_out (or held-out, heldout).
  CLI::Option* add_geometry(CLI::App& app, const std::string& help = "train or held_out");

  /// The environment's options (validated): the task, geometry, frame, control, a square camera and max_points
  /// (or the task's default).
  EnvOptions options() const;
};

/// The encoders agents.hpp's with_encoder builds: pprl, aux, pointnet.
const std::vector<std::string>& encoder_names();
/// --encoder pprl|aux|pointnet.
CLI::Option* add_encoder(CLI::App& app, std::string& encoder);
/// --precision fp32|bf16, the matmul precision (apply with nn::set_matmul_precision(nn::parse_matmul_precision)).
CLI::Option* add_precision(CLI::App& app, std::string& precision);

/// A run folder of train: the Trainer's checkpoint files in it.
std::filesystem::path policy_file(const std::filesystem::path& run);
std::filesystem::path training_state_file(const std::filesystem::path& run);
/// train's run folder when --out is not given: runs/TASK-ENCODER-sSEED (the task as given on the command line).
std::string default_run_folder(const std::string& task, const std::string& encoder, std::uint64_t seed);

/// What evaluate needs to rebuild a run's agent and environment. train writes it into the policy file's
/// metadata as run.task, run.encoder, run.camera, run.max_points, run.frame, run.control, run.seed; read() takes it
/// back from there (runs of earlier versions: run.conf's key=value lines; without frame: base; without control:
/// joint_velocity).
struct RunSettings {
  std::string task, encoder, frame = "base", control = "joint_velocity";
  int camera = 48, max_points = 128;
  std::uint64_t seed = 0;
  std::string source;  ///< where read() found them (for messages)

  /// The settings of a run of `encoder` with `seed` on the environment `env`.
  static RunSettings of(const EnvOptions& env, const std::string& encoder, std::uint64_t seed);
  /// The run.* metadata train writes.
  std::map<std::string, std::string> metadata() const;
  /// The settings of the run folder `run`; throws IoError naming the file and key that is missing or malformed.
  static RunSettings read(const std::filesystem::path& run);
  /// The run's environment on the given geometries (validated).
  EnvOptions env_options(Geometry geometry) const;
};

}  // namespace pprl::dart_env::cli
