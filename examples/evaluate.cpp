// Evaluates trained agents (the policy.safetensors that train writes) on a DART task's training or held-out
// geometries: the success rate and mean return with 95 % percentile-bootstrap confidence intervals over all
// episodes of all the runs given (the paper's metric: episodes and seeds pooled), and each run's own figures.
// The task, encoder and camera of each run are read from its run.conf.
//
//   evaluate [--geometry train|held_out] [--episodes N] [--seed S] [--stochastic] RUN_DIR...
#include <cstdio>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "agents.hpp"
#include "pprl/nn/frozen.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::dart_env;

namespace {

std::map<std::string, std::string> read_conf(const std::filesystem::path& dir) {
  const auto path = dir / "run.conf";
  std::ifstream f(path);
  require<IoError>(f.good(), "cannot read ", path.string(), " (is ", dir.string(), " a run of train?)");
  std::map<std::string, std::string> kv;
  std::string line;
  while (std::getline(f, line)) {
    const auto eq = line.find('=');
    if (eq != std::string::npos) kv[line.substr(0, eq)] = line.substr(eq + 1);
  }
  for (const char* key : {"task", "encoder", "camera", "max_points"})
    require<IoError>(kv.count(key), path.string(), " has no '", key, "'");
  return kv;
}

}  // namespace

int main(int argc, char** argv) try {
  Geometry geometry = Geometry::held_out;
  int episodes = 50;
  std::uint64_t seed = 5000000;
  bool stochastic = false;
  std::vector<std::filesystem::path> runs;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    auto value = [&]() -> std::string {
      require(i + 1 < argc, k, " needs a value");
      return argv[++i];
    };
    if (k == "--geometry") geometry = parse_geometry(value());
    else if (k == "--episodes") episodes = std::stoi(value());
    else if (k == "--seed") seed = std::stoull(value());
    else if (k == "--stochastic") stochastic = true;
    else if (k == "--help" || k == "-h" || k.rfind("--", 0) == 0) {
      std::fprintf(k.rfind("--h", 0) == 0 ? stdout : stderr,
                   "usage: evaluate [--geometry train|held_out] [--episodes N] [--seed S] [--stochastic] RUN_DIR...\n");
      return k == "--help" || k == "-h" ? 0 : 2;
    } else runs.emplace_back(k);
  }
  require(!runs.empty(), "give at least one run directory");
  std::vector<double> returns, successes;
  std::string task;
  for (const auto& dir : runs) {
    const auto conf = read_conf(dir);
    if (task.empty()) task = conf.at("task");
    require(conf.at("task") == task, dir.string(), " is a run of ", conf.at("task"), ", not ", task);
    EnvOptions opt;
    opt.task = parse_task(conf.at("task"));
    opt.geometry = geometry;
    opt.camera_width = opt.camera_height = std::stoi(conf.at("camera"));
    opt.max_points = std::stoi(conf.at("max_points"));
    if (conf.count("frame")) opt.frame = parse_frame(conf.at("frame"));
    const auto result = with_encoder(conf.at("encoder"), [&](auto type, auto) {
      using Enc = typename decltype(type)::type;
      InferencePolicy<Enc, kJoints, Head> loaded;
      loaded.load(dir / "policy.safetensors");
      nn::Frozen<InferencePolicy<Enc, kJoints, Head>> policy(loaded);  // acts with its weights packed once
      Rng noise(seed + 17);
      std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
      return evaluate<DartEnv>(make_env, episodes, seed, [&](const auto& batch, nn::Out<float> actions) {
        policy.act(batch, actions, stochastic ? ActMode::stochastic : ActMode::deterministic, &noise);
      });
    });
    std::printf("%s (%s): success rate %.0f%% [%.0f, %.0f], mean return %.1f [%.1f, %.1f] over %d episodes\n",
                dir.c_str(), conf.at("encoder").c_str(), 100 * result.success.mean, 100 * result.success.low,
                100 * result.success.high, result.ret.mean, result.ret.low, result.ret.high, episodes);
    returns.insert(returns.end(), result.returns.begin(), result.returns.end());
    successes.insert(successes.end(), result.successes.begin(), result.successes.end());
  }
  const auto s = bootstrap_mean(successes), r = bootstrap_mean(returns);
  std::printf("%s, %s geometries, %zu runs x %d %s episodes: success rate %.1f%% [95%% CI %.1f, %.1f], mean return "
              "%.1f [%.1f, %.1f]\n",
              task.c_str(), geometry == Geometry::train ? "training" : "held-out", runs.size(), episodes,
              stochastic ? "stochastic" : "deterministic", 100 * s.mean, 100 * s.low, 100 * s.high, r.mean, r.low,
              r.high);
  return 0;
} catch (const std::exception& e) {
  std::fprintf(stderr, "evaluate: %s\n", e.what());
  return 1;
}
