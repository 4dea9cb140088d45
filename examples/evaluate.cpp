// Evaluates policies on a DART task's training or held-out geometries: trained agents (the policy.safetensors
// that train writes, one run directory each) or the baselines that need no training (--policy random: actions
// uniform in [-1, 1]; --policy zero: every joint held still).
//
// Each run is evaluated on its own episodes: they are seeded from the run's seed (its run.conf; for a baseline,
// --seed S gives runs S, S + 1, ...) through rl::evaluation_seed, apart from every training episode and from the
// other runs', and apart between the two geometry sets. Per run it prints the success rate with its 95 % Wilson
// interval over the run's episodes and the mean return with a 95 % percentile-bootstrap interval; across runs,
// the paper's statistic: the mean of the runs' success rates with a 95 % stratified-bootstrap interval over runs
// (and the interquartile mean where there are 5 runs or more), and how many distinct start states were used.
// --csv FILE also writes one row per run.
//
//   evaluate [--geometry train|held_out] [--episodes N] [--stochastic] [--csv FILE] RUN_DIR...
//   evaluate --policy random|zero --task reach|push|open_drawer [--runs N] [--seed S] [--geometry ...]
//            [--episodes N] [--camera PIXELS] [--max-points N] [--frame world|base|camera] [--csv FILE]
#include <cstdio>
#include <fstream>
#include <map>
#include <set>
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
  for (const char* key : {"task", "encoder", "camera", "max_points", "seed"})
    require<IoError>(kv.count(key), path.string(), " has no '", key, "'");
  return kv;
}

template <class T, class Parse>
T option_value(const std::string& name, const std::string& text, Parse&& parse) {
  try {
    std::size_t used = 0;
    const T v = parse(text, &used);
    if (used == text.size()) return v;
  } catch (const std::exception&) {
  }
  throw InvalidArgument(pprl::detail::cat(name, ": '", text, "' is not a valid value"));
}
int int_option(const std::string& name, const std::string& text) {
  return option_value<int>(name, text, [](const std::string& s, std::size_t* n) { return std::stoi(s, n); });
}
std::uint64_t seed_option(const std::string& name, const std::string& text) {
  require(!text.empty() && text[0] != '-', name, ": '", text, "' is not a valid value");
  return option_value<std::uint64_t>(name, text,
                                     [](const std::string& s, std::size_t* n) { return std::stoull(s, n); });
}

void usage(std::FILE* to) {
  std::fprintf(to,
               "usage: evaluate [--geometry train|held_out] [--episodes N] [--stochastic] [--csv FILE] RUN_DIR...\n"
               "       evaluate --policy random|zero --task reach|push|open_drawer [--runs N] [--seed S]\n"
               "                [--geometry train|held_out] [--episodes N] [--camera PIXELS] [--max-points N]\n"
               "                [--frame world|base|camera] [--csv FILE]\n");
}

struct RunResult {
  std::string name, policy;
  std::uint64_t seed;
  EvalResult result;
};

}  // namespace

int main(int argc, char** argv) try {
  Geometry geometry = Geometry::held_out;
  int episodes = 50, baseline_runs = 3, camera = 48, max_points = 0;
  std::uint64_t first_seed = 0;
  bool stochastic = false;
  std::string policy = "trained", task_arg, frame = "base", csv;
  std::vector<std::filesystem::path> dirs;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    auto value = [&]() -> std::string {
      require(i + 1 < argc, k, " needs a value");
      return argv[++i];
    };
    if (k == "--geometry") geometry = parse_geometry(value());
    else if (k == "--episodes") episodes = int_option(k, value());
    else if (k == "--seed") first_seed = seed_option(k, value());
    else if (k == "--runs") baseline_runs = int_option(k, value());
    else if (k == "--policy") policy = value();
    else if (k == "--task") task_arg = value();
    else if (k == "--camera") camera = int_option(k, value());
    else if (k == "--max-points") max_points = int_option(k, value());
    else if (k == "--frame") frame = value();
    else if (k == "--csv") csv = value();
    else if (k == "--stochastic") stochastic = true;
    else if (k == "--help" || k == "-h") {
      usage(stdout);
      return 0;
    } else if (k.rfind("--", 0) == 0) {
      std::fprintf(stderr, "evaluate: unknown option '%s'\n", k.c_str());
      usage(stderr);
      return 2;
    } else {
      dirs.emplace_back(k);
    }
  }
  require(episodes > 0, "--episodes must be positive, got ", episodes);
  require(policy == "trained" || policy == "random" || policy == "zero", "--policy: '", policy,
          "' is not one of trained, random, zero");
  const bool baseline = policy != "trained";
  // the evaluation stream: held-out and training geometries draw different episodes (the Trainer's own
  // evaluations during training are stream 0)
  const std::uint64_t stream = geometry == Geometry::train ? 1 : 2;

  std::vector<RunResult> results;
  std::string task;
  std::set<std::uint64_t> starts;
  if (baseline) {
    require(dirs.empty(), "--policy ", policy, " takes no run directories (it needs no training)");
    require(!task_arg.empty(), "--policy ", policy, " needs --task");
    require(baseline_runs > 0, "--runs must be positive, got ", baseline_runs);
    EnvOptions opt;
    opt.task = parse_task(task_arg);
    task = task_name(opt.task);
    opt.geometry = geometry;
    opt.camera_width = opt.camera_height = camera;
    opt.max_points = max_points > 0 ? max_points : default_max_points(opt.task);
    opt.frame = parse_frame(frame);
    opt.validate();
    for (int r = 0; r < baseline_runs; ++r) {
      const std::uint64_t run_seed = first_seed + static_cast<std::uint64_t>(r);
      const std::uint64_t base = evaluation_seed(run_seed, stream);
      Rng actions_rng(evaluation_seed(run_seed, 7) ^ 0xAC7);
      std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
      auto res = evaluate<DartEnv>(make_env, episodes, base, [&](const auto&, nn::Out<float> a) {
        for (Eigen::Index i = 0; i < a.rows(); ++i)
          for (Eigen::Index j = 0; j < a.cols(); ++j)
            a(i, j) = policy == "random" ? static_cast<float>(actions_rng.uniform(-1.0, 1.0)) : 0.0f;
      });
      for (int e = 0; e < episodes; ++e) starts.insert(base + static_cast<std::uint64_t>(e));
      results.push_back({policy + " seed " + std::to_string(run_seed), policy, run_seed, std::move(res)});
    }
  } else {
    require(!dirs.empty(), "give at least one run directory (or --policy random|zero --task T)");
    for (const auto& dir : dirs) {
      const auto conf = read_conf(dir);
      if (task.empty()) task = conf.at("task");
      require(conf.at("task") == task, dir.string(), " is a run of ", conf.at("task"), ", not ", task);
      const std::uint64_t run_seed = seed_option(dir.string() + "/run.conf seed", conf.at("seed"));
      EnvOptions opt;
      opt.task = parse_task(conf.at("task"));
      opt.geometry = geometry;
      opt.camera_width = opt.camera_height = std::stoi(conf.at("camera"));
      opt.max_points = std::stoi(conf.at("max_points"));
      if (conf.count("frame")) opt.frame = parse_frame(conf.at("frame"));
      const std::uint64_t base = evaluation_seed(run_seed, stream);
      auto res = with_encoder(conf.at("encoder"), [&](auto type, auto) {
        using Enc = typename decltype(type)::type;
        InferencePolicy<Enc, kJoints, Head> loaded;
        loaded.load(dir / "policy.safetensors");
        nn::Frozen<InferencePolicy<Enc, kJoints, Head>> frozen(loaded);  // acts with its weights packed once
        Rng noise(base ^ 0x5EED);
        std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
        return evaluate<DartEnv>(make_env, episodes, base, [&](const auto& batch, nn::Out<float> actions) {
          frozen.act(batch, actions, stochastic ? ActMode::stochastic : ActMode::deterministic, &noise);
        });
      });
      for (int e = 0; e < episodes; ++e) starts.insert(base + static_cast<std::uint64_t>(e));
      results.push_back({dir.string(), conf.at("encoder"), run_seed, std::move(res)});
    }
  }

  std::vector<double> run_success, run_return;
  for (const auto& r : results) {
    const auto& e = r.result;
    std::printf("%s (%s): success %.1f%% [95%% Wilson %.1f, %.1f] over %d episodes, mean return %.1f "
                "[95%% bootstrap %.1f, %.1f]\n",
                r.name.c_str(), r.policy.c_str(), 100 * e.success.mean, 100 * e.success.low, 100 * e.success.high,
                episodes, e.ret.mean, e.ret.low, e.ret.high);
    run_success.push_back(e.success.mean);
    run_return.push_back(e.ret.mean);
  }
  const auto s = summarize_runs(run_success), ret = summarize_runs(run_return);
  std::printf("%s, %s geometries, %s policy, %zu runs x %d %s episodes (%zu distinct start states): success over "
              "runs %.1f%% [95%% stratified bootstrap over runs %.1f, %.1f]",
              task.c_str(), geometry == Geometry::train ? "training" : "held-out", policy.c_str(), results.size(),
              episodes, stochastic || policy == "random" ? "stochastic" : "deterministic", starts.size(),
              100 * s.mean.mean, 100 * s.mean.low, 100 * s.mean.high);
  if (s.iqm)
    std::printf(", IQM %.1f%% [%.1f, %.1f]", 100 * s.iqm->mean, 100 * s.iqm->low, 100 * s.iqm->high);
  std::printf("; mean return over runs %.1f [%.1f, %.1f]\n", ret.mean.mean, ret.mean.low, ret.mean.high);

  if (!csv.empty()) {
    std::ofstream f(csv);
    require<IoError>(f.good(), "--csv: cannot write ", csv);
    f << "run,policy,seed,task,geometry,episodes,success_rate,success_low,success_high,mean_return,return_low,"
         "return_high\n";
    for (const auto& r : results)
      f << r.name << ',' << r.policy << ',' << r.seed << ',' << task << ','
        << (geometry == Geometry::train ? "train" : "held_out") << ',' << episodes << ',' << r.result.success.mean
        << ',' << r.result.success.low << ',' << r.result.success.high << ',' << r.result.ret.mean << ','
        << r.result.ret.low << ',' << r.result.ret.high << '\n';
    require<IoError>(f.good(), "--csv: writing ", csv, " failed");
  }
  return 0;
} catch (const std::exception& e) {
  std::fprintf(stderr, "evaluate: %s\n", e.what());
  return 1;
}
