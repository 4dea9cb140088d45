#pragma once
// The training loop: a VectorEnv acts with warm-up actions (the reference: the policy with a fixed std of
// 0.75; SB3 and rl-tools: uniform) for warmup_steps environment steps, then with the stochastic policy, and
// after the warm-up SAC updates run at updates_per_step per environment step (the reference's replay ratio
// 64 at batch 512 is 64 / 512 = 0.125 updates per step). Periodic evaluation, a one-line progress display on a
// terminal (plain lines otherwise), CSV logs of the evaluations and of the losses, and checkpoints of the
// training state (resumable bit-identically) and of the inference policy.
//
// Over the ranks of a Collective (the agent's: Sac::set_collective, set before the Trainer is made), every rank
// runs this loop on its own environments (seeded rank_seed(seed, rank)) and its own replay buffer, in step: the
// step counts are the whole group's (each loop step adds envs x ranks steps), each update takes the rank's share
// (batch_size / ranks rows) of the global batch, and the agent's replicas stay identical (checked every log_every
// steps). Every rank runs its part of each evaluation's episodes (the results are summed into one, the same on
// every rank); rank 0 logs, shows progress and writes the policy; checkpoints hold the agent once (rank 0's
// file) and every rank's replay buffer, environments and generators (a file per rank), and resume bit-identically
// at the same number of ranks.
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <exception>
#include <cstdio>
#include <deque>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

#include "pprl/rl/checkpoint.hpp"
#include "pprl/rl/distributed.hpp"
#include "pprl/rl/evaluation.hpp"
#include "pprl/rl/replay.hpp"

namespace pprl::rl {

/// The loop's settings (environment steps count every environment's step). The defaults are the reference's
/// PPRL run (docs/reference.md section 6): 1 M steps, 10,000 warm-up steps acting with a fixed std of 0.75,
/// batch 512 at a replay ratio of 64 (0.125 updates per step), 100 stochastic evaluation episodes every 20,000
/// steps. Small tasks set their own (examples/train_pendulum.cpp uses the zoo's Pendulum settings).
struct TrainerConfig {
  std::int64_t total_steps = 1000000;  ///< environment steps to train for
  std::int64_t warmup_steps = 10000;   ///< steps before the first update, acting with warmup_mode
  ActMode warmup_mode = ActMode::fixed_std;
  double warmup_std = 0.75;            ///< the std of ActMode::fixed_std
  std::int64_t batch_size = 512;
  double updates_per_step = 0.125;     ///< SAC updates per environment step after the warm-up
  std::int64_t eval_every = 20000;     ///< environment steps between evaluations (0: only at the end)
  int eval_episodes = 100;
  bool eval_deterministic = false;     ///< false: sampled actions, as the reference; true: tanh(mean)
  /// evaluation episodes are seeded eval_seed, eval_seed + 1, ...; 0: evaluation_seed(seed, 0) (environment.hpp:
  /// apart from the training episodes, and different for every run seed); the same episodes at every evaluation
  /// of a run, so that its learning curve compares like with like
  std::uint64_t eval_seed = 0;
  std::int64_t log_every = 1000;       ///< environment steps per loss-CSV row and plain progress line
  std::string eval_csv, loss_csv;      ///< empty: no file
  std::string checkpoint_dir;          ///< empty: no checkpoints
  std::int64_t checkpoint_every = 0;   ///< environment steps between checkpoints (0: only at the end)
  bool checkpoint_replay = true;       ///< include the replay buffer (needed for an exact resume)
  bool progress = true;                ///< print progress (a one-line display on a terminal)
  /// Acting beside the learner: each loop step's actions and environment steps run on a thread of their own
  /// (with a copy of the policy, refreshed from the agent every actor_refresh_every updates, and
  /// actor_threads threads for the policy and the environments) while the learner does the updates that the
  /// steps before owe, on the transitions up to the step before. The same updates as the synchronous loop, on a
  /// replay one step behind and a policy up to one refresh behind: another run than the synchronous one, but as
  /// reproducible, and resumable bit-identically (a checkpoint first does the updates owed and refreshes the
  /// copy). false (the default): the synchronous loop.
  bool overlap_acting = false;
  /// Written into the policy file's metadata at each checkpoint (a program's settings of the run).
  std::map<std::string, std::string> policy_metadata;
  std::int64_t actor_refresh_every = 1;
  int actor_threads = 1;
  std::uint64_t seed = 0;              ///< environment episodes are seeded from it; acting noise too

  void validate() const {
    require(total_steps >= 0 && warmup_steps >= 0, "TrainerConfig: step counts must be >= 0");
    require(batch_size > 0, "TrainerConfig: batch_size must be positive");
    require(updates_per_step >= 0.0, "TrainerConfig: updates_per_step must be >= 0");
    require(eval_episodes > 0, "TrainerConfig: eval_episodes must be positive");
    require(log_every > 0, "TrainerConfig: log_every must be positive");
    require(actor_refresh_every > 0 && actor_threads > 0, "TrainerConfig: actor_refresh_every and actor_threads must "
            "be positive");
  }
};

/// Where the wall-clock time of a training run went (seconds, this process's run() calls): the policy choosing
/// actions, the environments' steps (physics and sensing), the replay buffer (storing and sampling), the SAC
/// updates, the evaluations, the checkpoints, and the rest (logs, progress, the loop itself).
/// With TrainerConfig::overlap_acting, acting and environment are the actor thread's (beside the updates, not part
/// of the sum), and waiting is the learner's time waiting for the actor's step.
struct TimeBreakdown {
  double acting = 0, environment = 0, replay = 0, updates = 0, evaluation = 0, checkpoints = 0, total = 0;
  double waiting = 0;
  bool overlapped = false;
  double other() const {
    return total - (overlapped ? waiting : acting + environment) - replay - updates - evaluation - checkpoints;
  }
  /// One line per part with its share of the total, as `train` prints it and writes to timing.txt.
  std::string table() const {
    std::string out;
    char buf[128];
    auto row = [&](const char* name, double t) {
      std::snprintf(buf, sizeof buf, "%-12s %9.1f s  %5.1f %%\n", name, t, total > 0 ? 100.0 * t / total : 0.0);
      out += buf;
    };
    row(overlapped ? "acting*" : "acting", acting);
    row(overlapped ? "environment*" : "environment", environment);
    if (overlapped) row("waiting", waiting);
    row("replay", replay);
    row("updates", updates);
    row("evaluation", evaluation);
    row("checkpoints", checkpoints);
    row("other", other());
    row("total", total);
    if (overlapped) out += "* on the actor thread, beside the updates\n";
    return out;
  }
};

/// Trains a Sac agent on a VectorEnv of Env, storing transitions in a ReplayT.
template <class SacT, Environment Env, class ReplayT>
class Trainer {
  using Clock = std::chrono::steady_clock;

 public:
  using Obs = typename Env::Obs;
  static_assert(SacT::A == Env::action_dim, "Trainer: the agent's action dimension differs from the environment's");
  static_assert(SacT::cloud_width == Obs::cloud_width && SacT::state_dim == Obs::state_dim,
                "Trainer: the agent's encoder expects other observations than the environment gives");

  TrainerConfig config;
  SacT& agent;
  VectorEnv<Env>& envs;
  ReplayT& replay;
  std::function<Env()> make_eval_env;
  std::int64_t env_steps = 0;
  std::optional<EvalResult> last_eval;

  Trainer(const TrainerConfig& cfg, SacT& sac, VectorEnv<Env>& venv, ReplayT& rb, std::function<Env()> make_env)
      : config(cfg), agent(sac), envs(venv), replay(rb), make_eval_env(std::move(make_env)),
        world_(sac.collective()), ranks_(world_size(world_)), rank_(world_rank(world_)),
        act_rng_(rank_seed(cfg.seed, world_rank(sac.collective())) ^ 0xA5A5) {
    config.validate();
    require(static_cast<int>(envs.size()) == replay.num_envs(), "Trainer: the replay buffer is for ",
            replay.num_envs(), " environments, the vector has ", envs.size());
    require(config.batch_size % ranks_ == 0, "Trainer: batch_size ", config.batch_size, " does not divide among ",
            ranks_, " ranks (each takes the same share of the global batch)");
  }

  /// With overlap_acting: does the updates owed and refreshes the acting copy, so that the state is the whole
  /// run's (save_state calls it; a resumed run starts from a fresh copy of the agent, as this one goes on).
  void settle() {
    auto t0 = Clock::now();
    pay_updates(config.batch_size / ranks_, t0);
    refresh_acting();
  }

  /// Whether this process is the one that evaluates, logs and writes the policy (rank 0; always without ranks).
  bool leader() const { return rank_ == 0; }

  /// Trains until total_steps environment steps (continuing from a loaded checkpoint).
  void run() {
    start_ = Clock::now();
    steps_at_start_ = env_steps;
    tty_ = config.progress && leader() && isatty(fileno(stdout));
    if (world_) check_replicas(agent, *world_, pprl::detail::cat("at the start of training (step ", env_steps, ")"));
    if (!started_) {
      // a fresh run, or a resumed one whose environments could not be restored: they start new episodes
      // (seeded past the ones already run)
      const auto& first = envs.reset(rank_seed(config.seed, rank_) + static_cast<std::uint64_t>(env_steps));
      if (replay.size() > 0 || replay_started_)
        replay.restart(first);
      else
        replay.start(first);
      started_ = true;
    }
    open_logs();
    const auto N = static_cast<std::int64_t>(envs.size());
    const std::int64_t share = config.batch_size / ranks_;  // this rank's rows of each update's batch
    nn::Mat<float> actions(N, SacT::A);
    timing_.overlapped = config.overlap_acting;
    if (config.overlap_acting) {
      loop_overlapped(actions, share);
    } else {
      loop(actions, share);
    }
    auto t0 = Clock::now();
    if (!last_eval || last_eval_step_ != env_steps) run_evaluation();
    lap(t0, timing_.evaluation);
    if (!config.checkpoint_dir.empty()) save_checkpoint();
    lap(t0, timing_.checkpoints);
    timing_.total += elapsed();
    show_progress(true);
    if (tty_) std::printf("\n");
    std::fflush(stdout);
  }

 private:
  // the synchronous loop: act, step, store, then the updates this step owes
  void loop(nn::Mat<float>& actions, std::int64_t share) {
    while (env_steps < config.total_steps) {
      auto t0 = Clock::now();
      obs_.assign(current_observations());
      if (env_steps < config.warmup_steps)
        agent.act(obs_, actions, config.warmup_mode, act_rng_, config.warmup_std);
      else
        agent.act(obs_, actions, ActMode::stochastic, act_rng_);
      lap(t0, timing_.acting);
      const auto& results = envs.step(actions);
      lap(t0, timing_.environment);
      const std::int64_t before = store_step(actions, results, t0);
      pay_updates(share, t0);
      after_step(before, t0);
    }
  }

  // a step's transitions into the replay, the step and episode counts, and the updates it owes (debt_); returns
  // the step count before it
  std::int64_t store_step(const nn::Mat<float>& actions, const std::vector<StepResult<Obs>>& results,
                          Clock::time_point& t0) {
    replay.add(actions, results, [&](int e) -> const Obs& { return envs.final_observation(static_cast<std::size_t>(e)); });
    lap(t0, timing_.replay);
    const std::int64_t before = env_steps, steps = static_cast<std::int64_t>(envs.size()) * ranks_;
    env_steps += steps;
    for (const auto& ep : envs.episodes()) {
      recent_.push_back(ep);
      if (recent_.size() > 20) recent_.pop_front();
      ++episodes_;
    }
    if (env_steps > config.warmup_steps) debt_ += config.updates_per_step * static_cast<double>(steps);
    return before;
  }

  // what follows a step in either loop: logs, the replicas' check, evaluations, checkpoints, progress
  void after_step(std::int64_t before, Clock::time_point& t0) {
    if (crossed(before, config.log_every)) {
      log_losses();
      if (world_) check_replicas(agent, *world_, pprl::detail::cat("at step ", env_steps));
    }
    if (config.eval_every > 0 && crossed(before, config.eval_every)) {
      lap(t0, scratch_time_);
      run_evaluation();
      lap(t0, timing_.evaluation);
    }
    if (!config.checkpoint_dir.empty() && config.checkpoint_every > 0 && crossed(before, config.checkpoint_every)) {
      lap(t0, scratch_time_);
      save_checkpoint();
      lap(t0, timing_.checkpoints);
    }
    show_progress(false);
  }

  // the updates owed (debt_ >= 1), on the calling thread
  void pay_updates(std::int64_t share, Clock::time_point& t0) {
    while (debt_ >= 1.0) {
      replay.sample(share, batch_);
      lap(t0, timing_.replay);
      accumulate(agent.update(batch_));
      lap(t0, timing_.updates);
      debt_ -= 1.0;
    }
  }

  // the acting copy of the policy takes the agent's parameters, buffers and encoder generators
  void refresh_acting() {
    if (!acting_) {
      typename SacT::Encoder enc;  // (an agent with PPRL+Aux cannot be copied whole: its caches cannot)
      enc = agent.encoder;
      Rng init(0);
      acting_ = std::make_unique<SacT>(agent.config, std::move(enc), init, 0);
      acting_->actor = agent.actor;
      acting_pairs_.clear();
      acting_buffers_.clear();
      acting_rngs_.clear();
      std::vector<nn::Param<typename SacT::T>*> a, b;
      agent.for_each_policy_param([&](const std::string&, auto& p) { a.push_back(&p); });
      acting_->for_each_policy_param([&](const std::string&, auto& p) { b.push_back(&p); });
      for (std::size_t i = 0; i < a.size(); ++i) acting_pairs_.emplace_back(a[i], b[i]);
      std::vector<nn::Buffer<typename SacT::T>*> c, d;
      agent.for_each_policy_buffer([&](const std::string&, auto& p) { c.push_back(&p); });
      acting_->for_each_policy_buffer([&](const std::string&, auto& p) { d.push_back(&p); });
      for (std::size_t i = 0; i < c.size(); ++i) acting_buffers_.emplace_back(c[i], d[i]);
      std::vector<Rng*> e, f;
      agent.encoder.for_each_rng([&](const std::string&, Rng& r) { e.push_back(&r); });
      acting_->encoder.for_each_rng([&](const std::string&, Rng& r) { f.push_back(&r); });
      for (std::size_t i = 0; i < e.size(); ++i) acting_rngs_.emplace_back(e[i], f[i]);
    } else {
      for (auto [from, to] : acting_pairs_) to->value = from->value;
      for (auto [from, to] : acting_buffers_) to->value = from->value;
      for (auto [from, to] : acting_rngs_) *to = *from;
    }
    refreshed_at_ = agent.updates;
  }

  // acting beside the learner (TrainerConfig::overlap_acting)
  void loop_overlapped(nn::Mat<float>& actions, std::int64_t share) {
    if (!acting_ || resumed_since_refresh_) refresh_acting();
    resumed_since_refresh_ = false;
    while (env_steps < config.total_steps) {
      auto t0 = Clock::now();
      obs_.assign(current_observations());
      const bool warm = env_steps < config.warmup_steps;
      const std::vector<StepResult<Obs>>* results = nullptr;
      std::exception_ptr failed;
      double acting = 0, environment = 0;
      std::thread actor([&] {
        try {
          set_default_threads(config.actor_threads);
          auto a0 = Clock::now();
          if (warm)
            acting_->act(obs_, actions, config.warmup_mode, act_rng_, config.warmup_std);
          else
            acting_->act(obs_, actions, ActMode::stochastic, act_rng_);
          lap(a0, acting);
          results = &envs.step(actions);
          lap(a0, environment);
        } catch (...) {
          failed = std::current_exception();
        }
      });
      try {
        pay_updates(share, t0);  // what the steps before owe, on the transitions up to the step before
      } catch (...) {
        actor.join();
        throw;
      }
      actor.join();
      lap(t0, timing_.waiting);
      timing_.acting += acting;
      timing_.environment += environment;
      if (failed) std::rethrow_exception(failed);
      const std::int64_t before = store_step(actions, *results, t0);
      if (agent.updates - refreshed_at_ >= config.actor_refresh_every) refresh_acting();
      after_step(before, t0);
    }
    auto t0 = Clock::now();
    pay_updates(share, t0);  // the last step's
  }

 public:
  /// Where this process's training time went so far (every run() call; not saved in checkpoints).
  const TimeBreakdown& timing() const { return timing_; }

  /// Evaluates the current policy (eval_episodes episodes) and logs the result. Over ranks every rank calls it
  /// together and runs its part of the episodes; the result is the whole evaluation's, on every rank.
  EvalResult run_evaluation() {
    // evaluation must not perturb training: the agent's generators (the encoder's FPS starts are drawn in eval
    // mode too) are restored afterwards, so a run with more or fewer evaluations trains identically
    std::vector<std::array<std::uint64_t, 6>> saved;
    agent.for_each_rng([&](const std::string&, Rng& r) { saved.push_back(r.state()); });
    const std::uint64_t eval_seed = config.eval_seed != 0 ? config.eval_seed : evaluation_seed(config.seed, 0);
    const ActMode mode = config.eval_deterministic ? ActMode::deterministic : ActMode::stochastic;
    // over ranks, every rank runs its part of the episodes (consecutive ones, with noise of its own), and the
    // returns and successes of all are summed into one result, the same on every rank
    const int E = config.eval_episodes;
    const int first = static_cast<int>(static_cast<std::int64_t>(E) * rank_ / ranks_);
    const int count = static_cast<int>(static_cast<std::int64_t>(E) * (rank_ + 1) / ranks_) - first;
    Rng noise(rank_seed(eval_seed ^ 0x5EED, rank_));
    EvalResult res;
    if (count > 0)
      res = evaluate<Env>(make_eval_env, count, eval_seed + static_cast<std::uint64_t>(first),
                          [&](const auto& obs, nn::Out<float> a) { agent.act(obs, a, mode, noise); });
    if (world_) {
      std::vector<double> all(2 * static_cast<std::size_t>(E), 0.0);  // returns, then successes
      for (int i = 0; i < count; ++i) {
        all[static_cast<std::size_t>(first + i)] = res.returns[static_cast<std::size_t>(i)];
        all[static_cast<std::size_t>(E + first + i)] = res.successes[static_cast<std::size_t>(i)];
      }
      world_->allreduce_sum(all);
      res.returns.assign(all.begin(), all.begin() + E);
      res.successes.assign(all.begin() + E, all.end());
      std::int64_t succeeded = 0;
      for (double v : res.successes) succeeded += v > 0.5 ? 1 : 0;
      res.ret = bootstrap_mean(res.returns);
      res.success = wilson_interval(succeeded, E);
    }
    std::size_t k = 0;
    agent.for_each_rng([&](const std::string&, Rng& r) { r.set_state(saved[k++]); });
    last_eval = res;
    last_eval_step_ = env_steps;
    if (eval_file_.is_open()) {
      eval_file_ << env_steps << ',' << agent.updates << ',' << elapsed() << ',' << res.ret.mean << ',' << res.ret.low
                 << ',' << res.ret.high << ',' << res.success.mean << ',' << res.returns.size() << ','
                 << res.success.low << ',' << res.success.high << '\n';
      eval_file_.flush();
    }
    if (config.progress && leader()) {
      if (tty_) std::printf("\r\x1b[K");
      std::printf("eval @ %lld steps: return %.1f [%.1f, %.1f] success %.2f (%zu episodes)\n",
                  static_cast<long long>(env_steps), res.ret.mean, res.ret.low, res.ret.high, res.success.mean,
                  res.returns.size());
      std::fflush(stdout);
    }
    return res;
  }

  /// Writes training_state.safetensors and policy.safetensors into checkpoint_dir (each atomically); over ranks,
  /// also every other rank's training_state.rank<r>.safetensors, and the policy on rank 0 only.
  void save_checkpoint() {
    if (config.overlap_acting) settle();
    std::filesystem::create_directories(config.checkpoint_dir);
    save_state(std::filesystem::path(config.checkpoint_dir) / "training_state.safetensors");
    if (leader())
      save_policy(agent, std::filesystem::path(config.checkpoint_dir) / "policy.safetensors", config.policy_metadata);
  }

  /// The file of rank r's training state beside rank 0's `path` (rank 0: path itself; rank r: the same name with
  /// .rank<r> before the extension).
  static std::filesystem::path rank_path(const std::filesystem::path& path, int r) {
    if (r == 0) return path;
    return path.parent_path() / (path.stem().string() + ".rank" + std::to_string(r) + path.extension().string());
  }

  /// Saves the full training state to one file (over ranks: rank 0's with the agent, every other rank's beside it,
  /// see rank_path; each rank writes a new file, and once every rank has written its own they all replace the old
  /// ones, so that a rank failing or dying while it writes leaves the last checkpoint as it was).
  void save_state(const std::filesystem::path& path) {
    if (config.overlap_acting) settle();
    if (!world_) return write_state(path, true);
    const auto mine = rank_path(path, rank_);
    auto fresh = mine;
    fresh += ".new";
    std::string failed;
    try {
      write_state(fresh, leader());
    } catch (const std::exception& e) {
      failed = e.what();
    }
    agree(failed, "write its checkpoint");
    std::filesystem::rename(fresh, mine);
  }

 private:
  void write_state(const std::filesystem::path& path, bool with_agent) {
    TensorArchive ar;
    if (with_agent) archive_agent(agent, ar);
    const bool with_replay = config.checkpoint_replay;
    if (with_replay) archive_replay(replay, ar);
    if constexpr (CheckpointableEnvironment<Env>)
      if (with_replay && started_) ar.add_copy<double>("envs.state", envs.save_state());
    ar.add_copy<std::int64_t>("trainer.counters", {env_steps, episodes_, started_ ? 1 : 0});
    ar.add_copy<double>("trainer.debt", {debt_});
    ar.add_rng("trainer.act_rng", act_rng_);
    ar.save(path, {{"pprl", "training_state"}, {"env_steps", std::to_string(env_steps)},
                   {"updates", std::to_string(agent.updates)}, {"replay", with_replay ? "yes" : "no"},
                   {"ranks", std::to_string(ranks_)}, {"rank", std::to_string(rank_)}});
  }
  // over ranks: every rank says whether its part went well (failed: empty or why not); when one did not, every rank
  // throws (that rank its own reason, the others a DistributedError naming it)
  void agree(const std::string& failed, const char* what) {
    std::vector<std::uint64_t> ok(static_cast<std::size_t>(ranks_));
    world_->allgather(failed.empty() ? 1 : 0, ok);
    std::string bad;
    for (std::size_t r = 0; r < ok.size(); ++r)
      if (!ok[r]) bad += (bad.empty() ? "" : ", ") + std::to_string(r);
    if (!failed.empty()) throw IoError(pprl::detail::cat("rank ", rank_, " of ", ranks_, " could not ", what, ": ", failed));
    if (!bad.empty())
      throw DistributedError(pprl::detail::cat("rank(s) ", bad, " of ", ranks_, " could not ", what,
                                         "; this rank's part is unchanged"));
  }

 public:

  /// Restores a training state. Everything is checked before anything changes (the counters, the generators, the
  /// agent's values, the replay buffer's invariants and the environments' saved layout): a damaged or foreign file
  /// is an IoError naming the tensor, and the trainer, the agent, the buffer and the environments stay as they
  /// were. Without a saved replay buffer, or without saved environments, the environments restart their episodes.
  /// Over ranks, every rank calls it with rank 0's path (rank_path finds its own file); the files must be of one
  /// checkpoint at this number of ranks, and when a rank's cannot be restored no rank changes anything.
  void load_state(const std::filesystem::path& path) {
    if (!world_) {
      auto st = io::SafeTensors::load(path);
      const auto& meta = st.metadata();
      const auto n = meta.find("ranks");
      require<IoError>(n == meta.end() || n->second == "1", st.source(), ": a training state of rank ",
                       meta.count("rank") ? meta.at("rank") : "?", " of ", n != meta.end() ? n->second : "?",
                       " ranks, not of one process (resume at the number of ranks the run was saved at)");
      return load_from(st, st);
    }
    std::optional<io::SafeTensors> agent_file, own_file;
    std::string failed;
    try {
      agent_file = io::SafeTensors::load(path);
      own_file = rank_ == 0 ? *agent_file : io::SafeTensors::load(rank_path(path, rank_));
      const auto& meta = own_file->metadata();
      const auto n = meta.find("ranks"), r = meta.find("rank");
      require<IoError>(n != meta.end() && n->second == std::to_string(ranks_) && r != meta.end() &&
                           r->second == std::to_string(rank_),
                       own_file->source(), ": a training state of rank ", r != meta.end() ? r->second : "?", " of ",
                       n != meta.end() ? n->second : "1", " ranks, not of rank ", rank_, " of ", ranks_,
                       " (resume at the number of ranks the run was saved at)");
      const auto steps = own_file->metadata().find("env_steps"), at = agent_file->metadata().find("env_steps");
      require<IoError>(steps != meta.end() && at != agent_file->metadata().end() && steps->second == at->second,
                       own_file->source(), ": saved at step ", steps != meta.end() ? steps->second : "?",
                       ", rank 0's file at step ", at != agent_file->metadata().end() ? at->second : "?",
                       " (the files are of different checkpoints)");
    } catch (const std::exception& e) {
      failed = e.what();
    }
    agree(failed, "read its checkpoint");
    load_from(*agent_file, *own_file, /*over_ranks=*/true);
  }

 private:
  // restores the agent from agent_st and the rest from st (the same file without ranks)
  void load_from(const io::SafeTensors& agent_st, const io::SafeTensors& st, bool over_ranks = false) {
    const std::string& src = st.source();
    std::array<std::int64_t, 3> c{};
    double debt = 0;
    Rng act;
    bool with_replay = false;
    typename ReplayT::Saved saved;
    [[maybe_unused]] bool restore_envs = false;
    std::vector<double> env_state;
    std::string failed;
    try {  // check (over ranks, every rank's checks end in agree() before anything changes)
      detail::require_tensor_of<std::int64_t>(st, "trainer.counters", 3);
      const auto cv = st.get<std::int64_t>("trainer.counters");
      std::copy(cv.begin(), cv.end(), c.begin());
      require<IoError>(c[0] >= 0 && c[0] <= detail::max_count, src, ": tensor 'trainer.counters' entry 0 (environment "
                       "steps) is ", c[0], ", outside [0, 2^62]");
      require<IoError>(c[1] >= 0 && c[1] <= detail::max_count, src, ": tensor 'trainer.counters' entry 1 (episodes) "
                       "is ", c[1], ", outside [0, 2^62]");
      require<IoError>(c[2] == 0 || c[2] == 1, src, ": tensor 'trainer.counters' entry 2 (started) is ", c[2],
                       ", expected 0 or 1");
      detail::require_tensor_of<double>(st, "trainer.debt", 1);
      debt = st.get<double>("trainer.debt")[0];
      require<IoError>(debt >= 0.0 && debt < 1.0, src, ": tensor 'trainer.debt' is ", debt,
                       ", outside [0, 1) (the fraction of an update carried over)");
      act = detail::read_rng(st, "trainer.act_rng");
      restore_agent(agent, agent_st, /*check_only=*/true);
      with_replay = st.contains("replay.counters");
      if (with_replay) {
        saved = read_replay(replay, st);
        require<IoError>(c[2] == 0 || saved.counters[1] >= 0, src, ": tensor 'trainer.counters' says the run had "
                         "started, but the saved replay buffer has not");
      }
      if constexpr (CheckpointableEnvironment<Env>) {
        if (with_replay && c[2] != 0 && st.contains("envs.state")) {
          detail::require_tensor_of<double>(st, "envs.state", -1);
          env_state = st.get<double>("envs.state");
          detail::check_vector_env_state(env_state, envs.size(), src);
          restore_envs = true;
        }
      }
    } catch (const std::exception& e) {
      if (!over_ranks) throw;
      failed = e.what();
    }
    if (over_ranks) agree(failed, "restore its checkpoint");
    // change: the replay buffer first (a swap, undone if the environments refuse their states), the environments
    // (on a copy where they can be copied), then what cannot fail any more
    if (with_replay) replay.swap(saved);
    if constexpr (CheckpointableEnvironment<Env>) {
      if (restore_envs) {
        try {
          load_envs(env_state, replay.newest_observations());
        } catch (...) {
          replay.swap(saved);
          throw;
        }
      }
    }
    restore_agent(agent, agent_st, /*check_only=*/false);
    resumed_since_refresh_ = true;
    env_steps = c[0];
    episodes_ = c[1];
    debt_ = debt;
    act_rng_ = act;
    if (with_replay) {
      replay_started_ = replay.started();
      started_ = restore_envs;
    }
    resumed_ = true;
  }

 private:

  // Restores the environments' saved states with the given current observations; when an environment refuses its
  // state, the vector stays as it was (loaded on a copy, or put back from its own saved state).
  void load_envs(std::span<const double> s, std::vector<Obs> observations)
    requires CheckpointableEnvironment<Env>
  {
    if constexpr (std::is_copy_constructible_v<VectorEnv<Env>> && std::is_move_assignable_v<VectorEnv<Env>>) {
      VectorEnv<Env> trial(envs);
      trial.load_state(s, std::move(observations));
      envs = std::move(trial);
    } else {
      const auto before = envs.save_state();
      auto current = current_observations();
      try {
        envs.load_state(s, std::move(observations));
      } catch (...) {
        envs.load_state(before, std::move(current));
        throw;
      }
    }
  }
  // adds the time since t0 to `to` and restarts t0
  static void lap(Clock::time_point& t0, double& to) {
    const auto now = Clock::now();
    to += std::chrono::duration<double>(now - t0).count();
    t0 = now;
  }
  bool crossed(std::int64_t before, std::int64_t every) const { return before / every != env_steps / every; }
  double elapsed() const { return std::chrono::duration<double>(Clock::now() - start_).count(); }

  std::vector<Obs> current_observations() const {
    std::vector<Obs> o;
    o.reserve(envs.size());
    for (const auto& r : envs.current()) o.push_back(r.observation);
    return o;
  }

  void open_logs() {
    if (!leader()) return;
    const auto mode = resumed_ ? std::ios::app : std::ios::trunc;
    if (!config.eval_csv.empty() && !eval_file_.is_open()) {
      const bool fresh = !resumed_ || !std::filesystem::exists(config.eval_csv);
      eval_file_.open(config.eval_csv, std::ios::out | mode);
      require<IoError>(eval_file_.good(), "Trainer: cannot write ", config.eval_csv);
      if (fresh) eval_file_ << "env_steps,updates,wall_seconds,mean_return,return_ci_low,return_ci_high,success_rate,episodes,"
                               "success_ci_low,success_ci_high\n";
    }
    if (!config.loss_csv.empty() && !loss_file_.is_open()) {
      const bool fresh = !resumed_ || !std::filesystem::exists(config.loss_csv);
      loss_file_.open(config.loss_csv, std::ios::out | mode);
      require<IoError>(loss_file_.good(), "Trainer: cannot write ", config.loss_csv);
      if (fresh)
        loss_file_ << "env_steps,updates,critic_loss,actor_loss,alpha_loss,alpha,aux_loss,q_mean,log_prob_mean,"
                      "recent_return,recent_success,steps_per_second\n";
    }
  }

  void accumulate(const UpdateInfo& u) {
    sum_.critic_loss += u.critic_loss;
    sum_.actor_loss += u.actor_loss;
    sum_.alpha_loss += u.alpha_loss;
    sum_.alpha += u.alpha;
    sum_.aux_loss += u.aux_loss;
    sum_.q_mean += u.q_mean;
    sum_.log_prob_mean += u.log_prob_mean;
    ++n_sum_;
    last_ = u;
  }
  std::pair<double, double> recent() const {
    if (recent_.empty()) return {std::nan(""), std::nan("")};
    double r = 0, s = 0;
    for (const auto& e : recent_) {
      r += e.ret;
      s += e.success ? 1.0 : 0.0;
    }
    return {r / static_cast<double>(recent_.size()), s / static_cast<double>(recent_.size())};
  }
  double steps_per_second() const {
    const double t = elapsed();
    return t > 0 ? static_cast<double>(env_steps - steps_at_start_) / t : 0.0;
  }
  void log_losses() {
    const double n = n_sum_ > 0 ? static_cast<double>(n_sum_) : 1.0;
    const auto [rr, rs] = recent();
    if (loss_file_.is_open()) {
      loss_file_ << env_steps << ',' << agent.updates << ',' << sum_.critic_loss / n << ',' << sum_.actor_loss / n
                 << ',' << sum_.alpha_loss / n << ',' << sum_.alpha / n << ',' << sum_.aux_loss / n << ','
                 << sum_.q_mean / n << ',' << sum_.log_prob_mean / n << ',' << rr << ',' << rs << ','
                 << steps_per_second() << '\n';
      loss_file_.flush();
    }
    if (config.progress && !tty_ && leader()) {
      std::printf("%s\n", status_line().c_str());
      std::fflush(stdout);
    }
    sum_ = UpdateInfo{};
    n_sum_ = 0;
  }
  std::string status_line() const {
    const auto [rr, rs] = recent();
    const double sps = steps_per_second();
    const double eta = sps > 0 ? static_cast<double>(config.total_steps - env_steps) / sps : 0.0;
    char recent_buf[64] = "return -  success -";  // no episode has ended yet
    if (!std::isnan(rr)) std::snprintf(recent_buf, sizeof recent_buf, "return %.1f  success %.2f", rr, rs);
    char buf[320];
    std::snprintf(buf, sizeof buf, "step %lld/%lld  %.0f steps/s  ETA %dm%02ds  %s  Lq %.3g  Lpi %.3g  alpha %.3g%s",
                  static_cast<long long>(env_steps), static_cast<long long>(config.total_steps), sps,
                  static_cast<int>(eta) / 60, static_cast<int>(eta) % 60, recent_buf, last_.critic_loss,
                  last_.actor_loss, last_.alpha,
                  SacT::Encoder::has_aux ? (" aux " + std::to_string(last_.aux_loss)).c_str() : "");
    return buf;
  }
  void show_progress(bool force) {
    if (!tty_) return;
    const auto now = Clock::now();
    if (!force && now - last_draw_ < std::chrono::milliseconds(250)) return;
    last_draw_ = now;
    std::printf("\r\x1b[K%s", status_line().c_str());
    std::fflush(stdout);
  }

  Collective* world_;  // the agent's ranks (null: this process alone)
  // overlap_acting: the acting copy of the policy and its (agent's, copy's) pairs
  std::unique_ptr<SacT> acting_;
  std::vector<std::pair<nn::Param<typename SacT::T>*, nn::Param<typename SacT::T>*>> acting_pairs_;
  std::vector<std::pair<nn::Buffer<typename SacT::T>*, nn::Buffer<typename SacT::T>*>> acting_buffers_;
  std::vector<std::pair<Rng*, Rng*>> acting_rngs_;
  std::int64_t refreshed_at_ = 0;
  bool resumed_since_refresh_ = false;
  int ranks_ = 1, rank_ = 0;
  Rng act_rng_;
  ObsBatch<Obs::cloud_width, Obs::state_dim> obs_;
  typename ReplayT::Batch batch_;
  std::deque<typename VectorEnv<Env>::Episode> recent_;
  std::int64_t episodes_ = 0, last_eval_step_ = -1, steps_at_start_ = 0;
  double debt_ = 0.0;
  bool started_ = false, resumed_ = false, tty_ = false, replay_started_ = false;
  UpdateInfo sum_, last_;
  std::int64_t n_sum_ = 0;
  std::ofstream eval_file_, loss_file_;
  Clock::time_point start_{}, last_draw_{};
  TimeBreakdown timing_;
  double scratch_time_ = 0;  // the log and progress time before an evaluation or a checkpoint (counted as other)
};

}  // namespace pprl::rl
