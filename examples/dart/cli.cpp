#include "cli.hpp"

#include <climits>
#include <cstdio>
#include <fstream>

#include "pprl/io/safetensors.hpp"

namespace pprl::dart_env::cli {

std::optional<int> parse(CLI::App& app, int argc, char** argv) {
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);  // --help prints the usage and gives 0; a bad value names its option, non-zero
  }
  return std::nullopt;
}

int fail(const char* program, const std::exception& e) {
  std::fprintf(stderr, "%s: %s\n", program, e.what());
  return 1;
}

CLI::Option* EnvArgs::add_task(CLI::App& app, const std::string& help) {
  return app.add_option("--task", task, help)->check(CLI::IsMember(task_names(true)));
}

CLI::Option* EnvArgs::add_camera(CLI::App& app, const std::string& help) {
  return app.add_option("--camera", camera, help)->check(CLI::Range(1, 1024));
}

CLI::Option* EnvArgs::add_max_points(CLI::App& app, const std::string& help) {
  return app.add_option("--max-points", max_points, help)->check(CLI::Range(0, 1000000000));
}

CLI::Option* EnvArgs::add_frame(CLI::App& app, const std::string& help) {
  return app.add_option("--frame", frame, help)->check(CLI::IsMember({"world", "base", "camera"}));
}

CLI::Option* EnvArgs::add_control(CLI::App& app, const std::string& help) {
  return app.add_option("--control", control, help)
      ->check(CLI::IsMember({"joint_velocity", "joint", "tip_velocity", "tip", "joint_position", "position"}));
}

CLI::Option* EnvArgs::add_geometry(CLI::App& app, const std::string& help) {
  return app.add_option("--geometry", geometry, help)->check(CLI::IsMember({"train", "held_out", "held-out", "heldout"}));
}

EnvOptions EnvArgs::options() const {
  EnvOptions o;
  o.task = parse_task(task);
  o.geometry = parse_geometry(geometry);
  o.frame = parse_frame(frame);
  o.control = parse_control(control);
  o.camera_width = o.camera_height = camera;
  o.max_points = max_points > 0 ? max_points : task_info(o.task).max_points;
  o.validate();
  return o;
}

const std::vector<std::string>& encoder_names() {
  static const std::vector<std::string> names{"pprl", "aux", "pointnet"};
  return names;
}

CLI::Option* add_encoder(CLI::App& app, std::string& encoder) {
  return app.add_option("--encoder", encoder, "pprl, aux (PPRL+Aux) or pointnet")->check(CLI::IsMember(encoder_names()));
}

CLI::Option* add_precision(CLI::App& app, std::string& precision) {
  return app.add_option("--precision", precision, "matmul precision, fp32 or bf16")
      ->check(CLI::IsMember({"fp32", "bf16"}));
}

std::filesystem::path policy_file(const std::filesystem::path& run) { return run / "policy.safetensors"; }
std::filesystem::path training_state_file(const std::filesystem::path& run) {
  return run / "training_state.safetensors";
}

std::string default_run_folder(const std::string& task, const std::string& encoder, std::uint64_t seed) {
  return "runs/" + task + "-" + encoder + "-s" + std::to_string(seed);
}

namespace {

// The keys of the run's settings, in the metadata after "run.", and in run.conf as they are.
constexpr const char* kTask = "task";
constexpr const char* kEncoder = "encoder";
constexpr const char* kCamera = "camera";
constexpr const char* kMaxPoints = "max_points";
constexpr const char* kFrame = "frame";
constexpr const char* kSeed = "seed";
constexpr const char* kControl = "control";
constexpr const char* kPrefix = "run.";

std::uint64_t unsigned_value(const std::string& where, const std::string& text, std::uint64_t max = UINT64_MAX) {
  std::size_t used = 0;
  std::uint64_t v = 0;
  try {
    v = std::stoull(text, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  require<IoError>(!text.empty() && text[0] != '-' && used == text.size() && v <= max, where, ": '", text,
                   "' is not an unsigned integer", max < UINT64_MAX ? detail::cat(" up to ", max) : std::string());
  return v;
}

}  // namespace

RunSettings RunSettings::of(const EnvOptions& env, const std::string& encoder, std::uint64_t seed) {
  RunSettings s;
  s.task = task_name(env.task);
  s.encoder = encoder;
  s.frame = frame_name(env.frame);
  s.control = control_name(env.control);
  s.camera = env.camera_width;
  s.max_points = env.max_points;
  s.seed = seed;
  return s;
}

std::map<std::string, std::string> RunSettings::metadata() const {
  const std::string p = kPrefix;
  return {{p + kTask, task},
          {p + kEncoder, encoder},
          {p + kCamera, std::to_string(camera)},
          {p + kMaxPoints, std::to_string(max_points)},
          {p + kFrame, frame},
          {p + kControl, control},
          {p + kSeed, std::to_string(seed)}};
}

RunSettings RunSettings::read(const std::filesystem::path& run) {
  std::map<std::string, std::string> kv;
  std::string source;
  const auto policy = policy_file(run);
  if (std::filesystem::exists(policy)) {
    const std::string p = kPrefix;
    const auto st = io::SafeTensors::load(policy);
    for (const auto& [k, v] : st.metadata())
      if (k.rfind(p, 0) == 0) kv[k.substr(p.size())] = v;
    source = policy.string() + " (metadata)";
  }
  if (kv.empty()) {
    const auto path = run / "run.conf";
    std::ifstream f(path);
    require<IoError>(f.good(), "cannot read the run's settings: ", policy.string(), " has no run.* metadata and ",
                     path.string(), " cannot be read (is ", run.string(), " a run of train?)");
    std::string line;
    while (std::getline(f, line)) {
      const auto eq = line.find('=');
      if (eq != std::string::npos) kv[line.substr(0, eq)] = line.substr(eq + 1);
    }
    source = path.string();
  }
  for (const char* key : {kTask, kEncoder, kCamera, kMaxPoints, kSeed})
    require<IoError>(kv.count(key), source, " has no '", key, "'");
  RunSettings s;
  s.source = source;
  s.task = kv.at(kTask);
  s.encoder = kv.at(kEncoder);
  if (kv.count(kFrame)) s.frame = kv.at(kFrame);
  if (kv.count(kControl)) s.control = kv.at(kControl);
  s.camera = static_cast<int>(unsigned_value(source + " " + kCamera, kv.at(kCamera), INT_MAX));
  s.max_points = static_cast<int>(unsigned_value(source + " " + kMaxPoints, kv.at(kMaxPoints), INT_MAX));
  s.seed = unsigned_value(source + " " + kSeed, kv.at(kSeed));
  return s;
}

EnvOptions RunSettings::env_options(Geometry geometry) const {
  EnvOptions o;
  o.task = parse_task(task);
  o.geometry = geometry;
  o.camera_width = o.camera_height = camera;
  o.max_points = max_points;
  o.frame = parse_frame(frame);
  o.control = parse_control(control);
  o.validate();
  return o;
}

}  // namespace pprl::dart_env::cli
