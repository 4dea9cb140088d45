// The DART programs' shared command-line pieces (cli.hpp): the environment's options and their checks, and the
// run's settings as train writes them and evaluate reads them back. Part of test_dart (test_dart.cpp has main).
#include <doctest/doctest.h>

#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include <unistd.h>

#include "cli.hpp"
#include "pprl/io/safetensors.hpp"

using namespace pprl::dart_env;

namespace {

// Parses args (after the program's name) into app; throws CLI11's error as app.parse does.
void parse_args(CLI::App& app, std::vector<std::string> args) {
  std::vector<char*> argv{const_cast<char*>("prog")};
  for (auto& a : args) argv.push_back(a.data());
  app.parse(static_cast<int>(argv.size()), argv.data());
}

// A fresh, empty folder under the system's temporary folder.
std::filesystem::path fresh_folder(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() / (name + "_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

}  // namespace

TEST_CASE("cli: the environment's options build EnvOptions; a bad value names its option") {
  cli::EnvArgs env;
  CLI::App app{"test", "prog"};
  env.add_task(app);
  env.add_camera(app);
  env.add_max_points(app);
  env.add_frame(app);
  env.add_control(app);
  env.add_geometry(app);
  SUBCASE("defaults: reach at 48 x 48, the task's scene points, base frame, training geometries") {
    parse_args(app, {});
    const auto o = env.options();
    CHECK(o.task == Task::reach);
    CHECK(o.camera_width == 48);
    CHECK(o.camera_height == 48);
    CHECK(o.max_points == task_info(Task::reach).max_points);
    CHECK(o.frame == Frame::base);
    CHECK(o.control == Control::joint_velocity);
    CHECK(o.geometry == Geometry::train);
  }
  SUBCASE("an alias, the task's default points, and the other choices") {
    parse_args(app, {"--task", "drawer", "--camera", "24", "--frame", "camera", "--geometry", "held-out", "--control", "tip"});
    const auto o = env.options();
    CHECK(o.task == Task::open_drawer);
    CHECK(o.max_points == task_info(Task::open_drawer).max_points);
    CHECK(o.camera_width == 24);
    CHECK(o.frame == Frame::camera);
    CHECK(o.geometry == Geometry::held_out);
    CHECK(o.control == Control::tip_velocity);
    parse_args(app, {"--max-points", "64"});
    CHECK(env.options().max_points == 64);
    parse_args(app, {"--control", "position"});
    CHECK(env.options().control == Control::joint_position);
  }
  SUBCASE("bad values") {
    for (const auto& [option, value] : std::vector<std::pair<std::string, std::string>>{
             {"--camera", "x"}, {"--camera", "0"}, {"--max-points", "-1"}, {"--task", "fly"},
             {"--frame", "hand"}, {"--geometry", "test"}, {"--control", "torque"}}) {
      CAPTURE(option);
      CAPTURE(value);
      try {
        parse_args(app, {option, value});
        FAIL("accepted");
      } catch (const CLI::ParseError& e) {
        CHECK(std::string(e.what()).find(option) != std::string::npos);
        std::ostringstream message;
        CHECK(app.exit(e, message, message) != 0);  // what cli::parse returns: the program's exit code
        CHECK(message.str().find(option) != std::string::npos);
      }
    }
  }
}

TEST_CASE("cli: --encoder and --precision take their choices only") {
  std::string encoder = "pprl", precision;
  CLI::App app{"test", "prog"};
  cli::add_encoder(app, encoder);
  cli::add_precision(app, precision);
  parse_args(app, {"--encoder", "pointnet", "--precision", "bf16"});
  CHECK(encoder == "pointnet");
  CHECK(precision == "bf16");
  CHECK(cli::encoder_names() == std::vector<std::string>{"pprl", "aux", "pointnet"});
  CHECK_THROWS_AS(parse_args(app, {"--encoder", "mlp"}), CLI::ParseError);
  CHECK_THROWS_AS(parse_args(app, {"--precision", "fp16"}), CLI::ParseError);
}

TEST_CASE("cli: the run's settings go into the policy's metadata and come back; earlier runs' run.conf") {
  EnvOptions env;
  env.task = Task::push;
  env.camera_width = env.camera_height = 32;
  env.max_points = 96;
  env.frame = Frame::world;
  env.control = Control::tip_velocity;
  const auto written = cli::RunSettings::of(env, "aux", 12345678901234ULL);
  const auto meta = written.metadata();
  CHECK(meta == std::map<std::string, std::string>{{"run.task", "push"},      {"run.encoder", "aux"},
                                                   {"run.camera", "32"},      {"run.max_points", "96"},
                                                   {"run.frame", "world"},    {"run.seed", "12345678901234"},
                                                   {"run.control", "tip_velocity"}});
  CHECK(cli::default_run_folder("push", "aux", 3) == "runs/push-aux-s3");
  CHECK(cli::policy_file("runs/a") == std::filesystem::path("runs/a/policy.safetensors"));
  CHECK(cli::training_state_file("runs/a") == std::filesystem::path("runs/a/training_state.safetensors"));

  const auto dir = fresh_folder("pprl_cli_run");
  SUBCASE("from the policy's metadata") {
    auto with_other = meta;
    with_other["pprl"] = "policy";  // metadata that is not the run's is left alone
    pprl::io::save_safetensors(cli::policy_file(dir), {}, with_other);
    const auto read = cli::RunSettings::read(dir);
    CHECK(read.task == "push");
    CHECK(read.encoder == "aux");
    CHECK(read.camera == 32);
    CHECK(read.max_points == 96);
    CHECK(read.frame == "world");
    CHECK(read.seed == 12345678901234ULL);
    CHECK(read.source.find("metadata") != std::string::npos);
    const auto o = read.env_options(Geometry::held_out);
    CHECK(o.task == Task::push);
    CHECK(o.camera_width == 32);
    CHECK(o.camera_height == 32);
    CHECK(o.max_points == 96);
    CHECK(o.frame == Frame::world);
    CHECK(o.control == Control::tip_velocity);
    CHECK(o.geometry == Geometry::held_out);
  }
  SUBCASE("from run.conf (a policy without run.* metadata), without frame: base, without control: joint_velocity") {
    pprl::io::save_safetensors(cli::policy_file(dir), {}, {{"pprl", "policy"}});
    std::ofstream(dir / "run.conf") << "task=reach\nencoder=pprl\ncamera=48\nmax_points=128\nseed=7\n";
    const auto read = cli::RunSettings::read(dir);
    CHECK(read.task == "reach");
    CHECK(read.frame == "base");
    CHECK(read.control == "joint_velocity");
    CHECK(read.env_options(Geometry::train).control == Control::joint_velocity);
    CHECK(read.seed == 7);
    CHECK(read.source == (dir / "run.conf").string());
  }
  SUBCASE("a missing or malformed setting names the file and the key") {
    std::ofstream(dir / "run.conf") << "task=reach\nencoder=pprl\ncamera=48\nmax_points=128\nseed=-7\n";
    CHECK_THROWS_WITH_AS(cli::RunSettings::read(dir), doctest::Contains("run.conf seed: '-7'"), pprl::IoError);
    std::ofstream(dir / "run.conf") << "task=reach\nencoder=pprl\ncamera=4x\nmax_points=128\nseed=7\n";
    CHECK_THROWS_WITH_AS(cli::RunSettings::read(dir), doctest::Contains("run.conf camera: '4x'"), pprl::IoError);
    std::ofstream(dir / "run.conf") << "task=reach\nencoder=pprl\nmax_points=128\nseed=7\n";
    CHECK_THROWS_WITH_AS(cli::RunSettings::read(dir), doctest::Contains("has no 'camera'"), pprl::IoError);
    std::filesystem::remove(dir / "run.conf");
    CHECK_THROWS_WITH_AS(cli::RunSettings::read(dir), doctest::Contains("a run of train?"), pprl::IoError);
  }
  std::filesystem::remove_all(dir);
}
