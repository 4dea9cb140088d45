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
#include <set>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "agents.hpp"
#include "cli.hpp"
#include "pprl/nn/frozen.hpp"

using namespace pprl;
using namespace pprl::rl;
using namespace pprl::dart_env;

namespace {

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
  return summarize_episodes(std::move(ret), success);
}

}  // namespace

int main(int argc, char** argv) try {
  int episodes = 50, baseline_runs = 3;
  std::uint64_t first_seed = 0;
  bool stochastic = false;
  std::string policy = "trained", csv;
  cli::EnvArgs env;  // a baseline's environment (a trained run's comes from the run), on these geometries
  env.task.clear();
  env.geometry = "held_out";
  std::vector<std::filesystem::path> dirs;
  CLI::App app{"Evaluates trained agents (run folders of train) or the random / zero-action baselines on a DART "
               "task.", "evaluate"};
  app.add_option("runs", dirs, "run folders of train (with --policy trained)");
  app.add_option("--policy", policy, "trained, random, zero or scripted (the task's solver, from the true state)")
      ->check(CLI::IsMember({"trained", "random", "zero", "scripted"}));
  env.add_geometry(app);
  app.add_option("--episodes", episodes, "episodes per run")->check(CLI::Range(1, 1000000000));
  app.add_flag("--stochastic", stochastic, "sampled actions instead of tanh(mean)");
  app.add_option("--csv", csv, "also write one row per run to this file");
  env.add_task(app, "the task of a baseline: a registered task (reach, push, open_drawer, ...)");
  app.add_option("--runs", baseline_runs, "baseline runs")->check(CLI::Range(1, 1000000000));
  app.add_option("--seed", first_seed, "the first baseline run's seed (the others follow)");
  env.add_camera(app, "a baseline's camera resolution");
  env.add_max_points(app, "a baseline's scene points (default: the task's)");
  env.add_frame(app, "a baseline's frame: world, base or camera");
  env.add_control(app, "a baseline's control: joint_velocity, tip_velocity or joint_position");
  if (const auto code = cli::parse(app, argc, argv)) return *code;
  const Geometry geometry = parse_geometry(env.geometry);
  const bool baseline = policy != "trained";
  // the evaluation stream: held-out and training geometries draw different episodes (the Trainer's own
  // evaluations during training are stream 0)
  const std::uint64_t stream = geometry == Geometry::train ? 1 : 2;

  std::vector<RunResult> results;
  std::string task;
  Control control = Control::joint_velocity;
  std::set<std::uint64_t> starts;
  if (baseline) {
    require(dirs.empty(), "--policy ", policy, " takes no run directories (it needs no training)");
    require(!env.task.empty(), "--policy ", policy, " needs --task");
    const EnvOptions opt = env.options();
    task = task_name(opt.task);
    control = opt.control;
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
      const auto run = cli::RunSettings::read(dir);
      const EnvOptions opt = run.env_options(geometry);
      if (task.empty()) {
        task = task_name(opt.task);
        control = opt.control;
      }
      require(task_name(opt.task) == task, dir.string(), " is a run of ", task_name(opt.task), ", not ", task);
      require(opt.control == control, dir.string(), " is a run with ", control_name(opt.control), " control, not ",
              control_name(control));
      const std::uint64_t run_seed = run.seed;
      const std::uint64_t base = evaluation_seed(run_seed, stream);
      auto res = with_encoder(run.encoder, [&](auto type, auto) {
        using Enc = typename decltype(type)::type;
        InferencePolicy<Enc, kJoints, Head> loaded;
        loaded.load(cli::policy_file(dir));
        nn::Frozen<InferencePolicy<Enc, kJoints, Head>> frozen(loaded);  // acts with its weights packed once
        Rng noise(base ^ 0x5EED);
        std::function<DartEnv()> make_env = [opt] { return DartEnv(opt); };
        return evaluate<DartEnv>(make_env, episodes, base, [&](const auto& batch, nn::Out<float> actions) {
          frozen.act(batch, actions, stochastic ? ActMode::stochastic : ActMode::deterministic, &noise);
        });
      });
      for (int e = 0; e < episodes; ++e) starts.insert(base + static_cast<std::uint64_t>(e));
      results.push_back({dir.string(), run.encoder, run_seed, std::move(res)});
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
  const std::string control_text =
      control == Control::joint_velocity ? "" : std::string(" (") + control_name(control) + " control)";
  std::printf("%s%s, %s geometries, %s policy, %zu runs x %d %s episodes (%zu distinct start states): success over "
              "runs %.1f%% [95%% stratified bootstrap over runs %.1f, %.1f]",
              task.c_str(), control_text.c_str(), geometry == Geometry::train ? "training" : "held-out", policy.c_str(), results.size(),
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
  return cli::fail("evaluate", e);
}
