// Evaluates policies on a DART task's training or held-out geometries: trained agents (the policy.safetensors
// that train writes, one run directory each) or the baselines that need no training (--policy random: actions
// uniform in [-1, 1]; --policy zero: every joint held still; --policy scripted: the task's scripted solver, which
// reads the simulator's true state, DartEnv::scripted_action: the upper baseline).
//
// Each run is evaluated on its own episodes: they are seeded from the run's seed (the run.* metadata of its
// policy.safetensors; for a baseline,
// --seed S gives runs S, S + 1, ...) through rl::evaluation_seed, apart from every training episode and from the
// other runs', and apart between the two geometry sets. Per run it prints the success rate with its 95 % Wilson
// interval over the run's episodes and the mean return with a 95 % percentile-bootstrap interval; across runs,
// the paper's statistic: the mean of the runs' success rates with a 95 % stratified-bootstrap interval over runs
// (and the interquartile mean where there are 5 runs or more), and how many distinct start states were used.
// --csv FILE also writes one row per run.
//
//   evaluate [--geometry train|held_out] [--episodes N] [--stochastic] [--csv FILE] RUN_DIR...
//   evaluate --policy random|zero|scripted --task reach|push|open_drawer|... [--runs N] [--seed S] [--geometry ...]
//            [--episodes N] [--camera PIXELS] [--max-points N] [--frame world|base|camera] [--csv FILE]
#include <cstdio>
#include <fstream>
#include <map>
#include <set>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "agents.hpp"
#include "pprl/nn/frozen.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::dart_env;

namespace {

// The run's settings: the run.* metadata that train writes into policy.safetensors (older runs: run.conf's
// key=value lines); "source" names where they came from.
std::map<std::string, std::string> read_conf(const std::filesystem::path& dir) {
  std::map<std::string, std::string> kv;
  const auto policy = dir / "policy.safetensors";
  if (std::filesystem::exists(policy)) {
    const auto st = io::SafeTensors::load(policy);
    for (const auto& [k, v] : st.metadata())
      if (k.rfind("run.", 0) == 0) kv[k.substr(4)] = v;
    if (!kv.empty()) kv["source"] = policy.string() + " (metadata)";
  }
  if (kv.empty()) {
    const auto path = dir / "run.conf";
    std::ifstream f(path);
    require<IoError>(f.good(), "cannot read the run's settings: ", policy.string(), " has no run.* metadata and ",
                     path.string(), " cannot be read (is ", dir.string(), " a run of train?)");
    std::string line;
    while (std::getline(f, line)) {
      const auto eq = line.find('=');
      if (eq != std::string::npos) kv[line.substr(0, eq)] = line.substr(eq + 1);
    }
    kv["source"] = path.string();
  }
  for (const char* key : {"task", "encoder", "camera", "max_points", "seed"})
    require<IoError>(kv.count(key), kv.at("source"), " has no '", key, "'");
  return kv;
}

std::uint64_t seed_value(const std::string& where, const std::string& text) {
  std::size_t used = 0;
  std::uint64_t v = 0;
  try {
    v = std::stoull(text, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  require<IoError>(!text.empty() && text[0] != '-' && used == text.size(), where, ": '", text,
                   "' is not a seed (an unsigned integer)");
  return v;
}

struct RunResult {
  std::string name, policy;
  std::uint64_t seed;
  EvalResult result;
};

// The scripted solver on `episodes` episodes seeded base, base + 1, ... (as evaluate() seeds them), each in an
// environment of its own, spread over the threads; the same statistics as evaluate().
EvalResult evaluate_scripted(const EnvOptions& opt, int episodes, std::uint64_t base) {
  std::vector<double> ret(static_cast<std::size_t>(episodes), 0.0);
  std::vector<char> success(static_cast<std::size_t>(episodes), 0);
  parallel_for(static_cast<std::int64_t>(episodes), 0, [&](std::int64_t e) {
    const auto i = static_cast<std::size_t>(e);
    DartEnv env(opt);
    env.reset(base + static_cast<std::uint64_t>(e));
    for (;;) {
      const auto a = env.scripted_action();
      const auto r = env.step(a);
      ret[i] += r.reward;
      if (r.success) success[i] = 1;
      if (r.terminated || r.truncated) break;
    }
  });
  EvalResult out;
  out.returns = ret;
  std::int64_t succeeded = 0;
  for (auto s : success) {
    out.successes.push_back(s ? 1.0 : 0.0);
    succeeded += s ? 1 : 0;
  }
  out.ret = bootstrap_mean(out.returns);
  out.success = wilson_interval(succeeded, episodes);
  return out;
}

}  // namespace

int main(int argc, char** argv) try {
  Geometry geometry = Geometry::held_out;
  int episodes = 50, baseline_runs = 3, camera = 48, max_points = 0;
  std::uint64_t first_seed = 0;
  bool stochastic = false;
  std::string policy = "trained", task_arg, frame = "base", csv, geometry_name = "held_out";
  std::vector<std::filesystem::path> dirs;
  CLI::App app{"Evaluates trained agents (run folders of train) or the random / zero-action baselines on a DART "
               "task.", "evaluate"};
  app.add_option("runs", dirs, "run folders of train (with --policy trained)");
  app.add_option("--policy", policy, "trained, random, zero or scripted (the task's solver, from the true state)")
      ->check(CLI::IsMember({"trained", "random", "zero", "scripted"}));
  app.add_option("--geometry", geometry_name, "train or held_out")
      ->check(CLI::IsMember({"train", "held_out", "held-out", "heldout"}));
  app.add_option("--episodes", episodes, "episodes per run")->check(CLI::Range(1, 1000000000));
  app.add_flag("--stochastic", stochastic, "sampled actions instead of tanh(mean)");
  app.add_option("--csv", csv, "also write one row per run to this file");
  app.add_option("--task", task_arg, "the task of a baseline: a registered task (reach, push, open_drawer, ...)")
      ->check(CLI::IsMember(task_names(true)));
  app.add_option("--runs", baseline_runs, "baseline runs")->check(CLI::Range(1, 1000000000));
  app.add_option("--seed", first_seed, "the first baseline run's seed (the others follow)");
  app.add_option("--camera", camera, "a baseline's camera resolution")->check(CLI::Range(1, 1024));
  app.add_option("--max-points", max_points, "a baseline's scene points (default: the task's)")
      ->check(CLI::Range(0, 1000000000));
  app.add_option("--frame", frame, "a baseline's frame: world, base or camera")
      ->check(CLI::IsMember({"world", "base", "camera"}));
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);  // --help prints the usage and exits 0; a bad value names its option, exit 2
  }
  geometry = parse_geometry(geometry_name);
  require(episodes > 0, "--episodes must be positive, got ", episodes);
  require(policy == "trained" || policy == "random" || policy == "zero" || policy == "scripted", "--policy: '",
          policy, "' is not one of trained, random, zero, scripted");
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
      auto res = policy == "scripted"
                     ? evaluate_scripted(opt, episodes, base)
                     : evaluate<DartEnv>(make_env, episodes, base, [&](const auto&, nn::Out<float> a) {
                         for (Eigen::Index i = 0; i < a.rows(); ++i)
                           for (Eigen::Index j = 0; j < a.cols(); ++j)
                             a(i, j) = policy == "random" ? static_cast<float>(actions_rng.uniform(-1.0, 1.0)) : 0.0f;
                       });
      for (int e = 0; e < episodes; ++e) starts.insert(base + static_cast<std::uint64_t>(e));
      results.push_back({policy + " seed " + std::to_string(run_seed), policy, run_seed, std::move(res)});
    }
  } else {
    require(!dirs.empty(), "give at least one run directory (or --policy random|zero|scripted --task T)");
    for (const auto& dir : dirs) {
      const auto conf = read_conf(dir);
      if (task.empty()) task = conf.at("task");
      require(conf.at("task") == task, dir.string(), " is a run of ", conf.at("task"), ", not ", task);
      const std::uint64_t run_seed = seed_value(conf.at("source") + " seed", conf.at("seed"));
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
