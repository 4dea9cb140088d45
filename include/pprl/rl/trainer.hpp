#pragma once
// The training loop: a VectorEnv acts, optionally first with a demonstrator's actions for demo_steps steps
// (set_demonstrator), then with warm-up actions (the reference: the policy with a fixed std of
// 0.75; SB3 and rl-tools: uniform) for warmup_steps environment steps, then with the stochastic policy, and
// after the warm-up SAC updates run at updates_per_step per environment step (the reference's replay ratio
// 64 at batch 512 is 64 / 512 = 0.125 updates per step). Around this core loop its observers (observers.hpp):
// periodic evaluation, a one-line progress display on a terminal (plain lines otherwise), CSV logs of the
// evaluations and of the losses, and checkpoints of the training state (resumable bit-identically) and of the
// inference policy.
//
// Over the ranks of a Collective (the agent's: Sac::set_collective, set before the Trainer is made), every rank
// runs this loop on its own environments (seeded rank_seed(seed, rank)) and its own replay buffer, in step: the
// step counts are the whole group's (each loop step adds envs x ranks steps), each update takes the rank's share
// (batch_size / ranks rows) of the global batch, and the agent's replicas stay identical (checked every log_every
// steps). Every rank runs its part of each evaluation's episodes (the results are summed into one, the same on
// every rank); rank 0 logs, shows progress and writes the policy; checkpoints hold the agent once (rank 0's
// file) and every rank's replay buffer, environments and generators (a file per rank), and resume bit-identically
// at the same number of ranks.
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <exception>
#include <deque>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

#include "pprl/rl/checkpoint.hpp"
#include "pprl/rl/observers.hpp"
#include "pprl/rl/distributed.hpp"
#include "pprl/rl/evaluation.hpp"
#include "pprl/rl/replay.hpp"

namespace pprl::rl {

/// Trains a Sac agent on a VectorEnv of Env, storing transitions in a ReplayT: the core loop (act, step, store,
/// update) and its observers (observers.hpp: the logs, the replicas' check, the evaluations, the checkpoints, the
/// progress display, then any added with add_observer).
template <TrainableAgent SacT, Environment Env, class ReplayT>
class Trainer {
  using Clock = std::chrono::steady_clock;

 public:
  using Agent = SacT;
  using Observer = TrainingObserver<Trainer>;
  using Obs = typename Env::Obs;
  using EnvState = typename detail::vector_env_state<Env>::type;  ///< what save_state keeps of the environments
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
    observers_ = {&csv_, &replicas_, &evaluation_, &checkpoints_, &console_};
  }
  // the observers are the trainer's own members: neither copied nor moved
  Trainer(const Trainer&) = delete;
  Trainer& operator=(const Trainer&) = delete;

  /// Adds an observer, called after the built-in ones at every hook (on every rank); it must outlive the runs.
  void add_observer(Observer& o) { observers_.push_back(&o); }

  /// The actions of the first TrainerConfig::demo_steps steps: called once per step for each of this rank's
  /// environments i (in order, on the thread that steps them), it writes action_dim values in [-1, 1] into
  /// `action` for the environment's current state; `rng` is the trainer's acting generator (saved in checkpoints),
  /// for noise a demonstrator adds. A demonstrator with state of its own (a solver's phase) keeps it in the
  /// environment, which resets it with each episode.
  using Demonstrator = std::function<void(std::size_t i, Env& env, std::span<float> action, Rng& rng)>;
  void set_demonstrator(Demonstrator d) { demonstrator_ = std::move(d); }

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
    require(config.demo_steps <= env_steps || static_cast<bool>(demonstrator_), "Trainer: demo_steps is ",
            config.demo_steps, " but no demonstrator is set (Trainer::set_demonstrator)");
    start_ = Clock::now();
    steps_at_start_ = env_steps;
    running_ = true;
    struct Stop {  // (however run() ends) this call's seconds join the run's
      Trainer& t;
      ~Stop() {
        t.seconds_before_ += t.elapsed();
        t.running_ = false;
      }
    } stop{*this};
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
    for (Observer* o : observers_) o->on_start(*this);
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
    for (Observer* o : observers_) {
      o->on_end(*this);
      lap(t0, o->time_slot() ? timing_.*(o->time_slot()) : scratch_time_);
    }
    timing_.total += elapsed();
  }

  /// For observers: whether this process is rank 0 or alone (it logs and writes the policy), the ranks (null:
  /// alone), whether the state was loaded from a checkpoint, the step of the last evaluation (-1: none yet),
  /// the episodes finished, the mean return and success of the last 20 finished episodes (NaN before the
  /// first), the seconds and steps per second of this run() call, and the run's seconds of training since step 0
  /// (over every run() call, and over the pieces of a resumed run: a training state keeps them; eval.csv's
  /// wall_seconds column).
  Collective* world() const { return world_; }
  bool resumed() const { return resumed_; }
  std::int64_t evaluated_at() const { return last_eval_step_; }
  std::int64_t episodes() const { return episodes_; }
  std::pair<double, double> recent() const {
    if (recent_.empty()) return {std::nan(""), std::nan("")};
    double r = 0, s = 0;
    for (const auto& e : recent_) {
      r += e.ret;
      s += e.success ? 1.0 : 0.0;
    }
    return {r / static_cast<double>(recent_.size()), s / static_cast<double>(recent_.size())};
  }
  double elapsed() const { return std::chrono::duration<double>(Clock::now() - start_).count(); }
  double training_seconds() const { return seconds_before_ + (running_ ? elapsed() : 0.0); }
  double steps_per_second() const {
    const double t = elapsed();
    return t > 0 ? static_cast<double>(env_steps - steps_at_start_) / t : 0.0;
  }

 private:
  // the synchronous loop: act, step, store, then the updates this step owes
  void loop(nn::Mat<float>& actions, std::int64_t share) {
    while (env_steps < config.total_steps) {
      auto t0 = Clock::now();
      obs_.assign(current_observations());
      choose_actions(agent, actions);
      lap(t0, timing_.acting);
      const auto& results = envs.step(actions);
      lap(t0, timing_.environment);
      const std::int64_t before = store_step(actions, results, t0);
      pay_updates(share, t0);
      after_step(before, t0);
    }
  }

  // this step's actions: the demonstrator's, the warm-up policy's or the stochastic policy's
  void choose_actions(SacT& policy, nn::Mat<float>& actions) {
    if (env_steps < config.demo_steps) {
      std::array<float, SacT::A> a{};
      for (std::size_t i = 0; i < envs.size(); ++i) {
        a.fill(std::nanf(""));
        demonstrator_(i, envs.env(i), std::span<float>(a), act_rng_);
        for (int k = 0; k < SacT::A; ++k) {
          const float v = a[static_cast<std::size_t>(k)];
          require(v >= -1.0f && v <= 1.0f, "Trainer: the demonstrator's action ", k, " for environment ", i, " at step ",
                  env_steps, " is ", v, ", not in [-1, 1]");
          actions(static_cast<Eigen::Index>(i), k) = v;
        }
      }
    } else if (env_steps < config.warmup_steps) {
      policy.act(obs_, actions, config.warmup_mode, act_rng_, config.warmup_std);
    } else {
      policy.act(obs_, actions, ActMode::stochastic, act_rng_);
    }
  }

  // a step's transitions into the replay, the step and episode counts, and the updates it owes (debt_); returns
  // the step count before it
  std::int64_t store_step(const nn::Mat<float>& actions, const std::vector<StepResult<Obs>>& results,
                          Clock::time_point& t0) {
    if (env_steps < config.demo_steps) {  // the demonstrator's transitions: where they lie in the replay
      const std::int64_t at = replay.next_index();
      if (demo_end_ <= demo_first_) demo_first_ = at;
      demo_end_ = at + static_cast<std::int64_t>(envs.size());
    }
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

  // what follows a step in either loop: the observers, each one's time counted where it says
  void after_step(std::int64_t before, Clock::time_point& t0) {
    for (Observer* o : observers_) {
      o->on_step(*this, before);
      lap(t0, o->time_slot() ? timing_.*(o->time_slot()) : scratch_time_);
    }
  }

  // the updates owed (debt_ >= 1), on the calling thread
  void pay_updates(std::int64_t share, Clock::time_point& t0) {
    while (debt_ >= 1.0) {
      if (config.demo_share > 0.0 && demo_end_ > demo_first_)
        replay.sample_with_share(share, batch_, demo_first_, demo_end_, config.demo_share);
      else
        replay.sample(share, batch_);
      lap(t0, timing_.replay);
      const UpdateInfo u = agent.update(batch_);
      lap(t0, timing_.updates);
      for (Observer* o : observers_) o->on_update(*this, u);
      lap(t0, scratch_time_);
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
      const std::vector<StepResult<Obs>>* results = nullptr;
      std::exception_ptr failed;
      double acting = 0, environment = 0;
      std::thread actor([&] {
        try {
          set_default_threads(config.actor_threads);
          auto a0 = Clock::now();
          choose_actions(*acting_, actions);  // env_steps changes only after the join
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
    std::vector<Rng::State> saved;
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
      res = summarize_episodes(std::vector<double>(all.begin(), all.begin() + E),
                               std::vector<double>(all.begin() + E, all.end()));
    }
    std::size_t k = 0;
    agent.for_each_rng([&](const std::string&, Rng& r) { r.set_state(saved[k++]); });
    last_eval = res;
    last_eval_step_ = env_steps;
    for (Observer* o : observers_) o->on_evaluation(*this, res);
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
      if (with_replay && started_) envs.save_state().write(StateWriter(ar, "envs."));
    ar.add_copy<std::int64_t>("trainer.env_steps", {env_steps});
    ar.add_copy<std::int64_t>("trainer.episodes", {episodes_});
    ar.add_copy<std::int64_t>("trainer.started", {started_ ? 1 : 0});
    ar.add_copy<double>("trainer.debt", {debt_});
    ar.add_copy<double>("trainer.wall_seconds", {training_seconds()});
    ar.add_rng("trainer.act_rng", act_rng_);
    ar.add_copy<std::int64_t>("trainer.demo_transitions", {demo_first_, demo_end_});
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
  /// agent's values, the replay buffer's invariants and the environments' named states): a damaged or foreign file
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
  // the loop's counters: environment steps, episodes, whether the run had started (files before the named tensors
  // held the three in one tensor, trainer.counters, which is still read)
  static std::array<std::int64_t, 3> read_counters(const io::SafeTensors& st) {
    std::array<std::int64_t, 3> c{};
    if (st.contains("trainer.counters") && !st.contains("trainer.env_steps")) {
      detail::require_tensor_of<std::int64_t>(st, "trainer.counters", 3);
      const auto cv = st.get<std::int64_t>("trainer.counters");
      std::copy(cv.begin(), cv.end(), c.begin());
      for (int i = 0; i < 2; ++i)
        require<IoError>(c[i] >= 0 && c[i] <= detail::max_count, st.source(), ": tensor 'trainer.counters' entry ", i,
                         " is ", c[i], ", outside [0, 2^62]");
      require<IoError>(c[2] == 0 || c[2] == 1, st.source(), ": tensor 'trainer.counters' entry 2 (started) is ", c[2],
                       ", expected 0 or 1");
      return c;
    }
    c[0] = detail::read_count(st, "trainer.env_steps");
    c[1] = detail::read_count(st, "trainer.episodes");
    c[2] = detail::read_count(st, "trainer.started");
    require<IoError>(c[2] <= 1, st.source(), ": tensor 'trainer.started' is ", c[2], ", expected 0 or 1");
    return c;
  }

  // restores the agent from agent_st and the rest from st (the same file without ranks)
  void load_from(const io::SafeTensors& agent_st, const io::SafeTensors& st, bool over_ranks = false) {
    const std::string& src = st.source();
    std::array<std::int64_t, 3> c{};
    double debt = 0, seconds = 0;
    Rng act;
    std::array<std::int64_t, 2> demo{0, 0};
    bool with_replay = false;
    typename ReplayT::Saved saved;
    [[maybe_unused]] bool restore_envs = false;
    EnvState env_state{};
    std::string failed;
    try {  // check (over ranks, every rank's checks end in agree() before anything changes)
      c = read_counters(st);
      detail::require_tensor_of<double>(st, "trainer.debt", 1);
      debt = st.get<double>("trainer.debt")[0];
      require<IoError>(debt >= 0.0 && debt < 1.0, src, ": tensor 'trainer.debt' is ", debt,
                       ", outside [0, 1) (the fraction of an update carried over)");
      act = detail::read_rng(st, "trainer.act_rng");
      if (st.contains("trainer.wall_seconds")) {  // (files before it: the resumed run's seconds count from 0)
        detail::require_tensor_of<double>(st, "trainer.wall_seconds", 1);
        seconds = st.get<double>("trainer.wall_seconds")[0];
        require<IoError>(std::isfinite(seconds) && seconds >= 0.0, src, ": tensor 'trainer.wall_seconds' is ", seconds,
                         ", not a number of seconds");
      }
      if (st.contains("trainer.demo_transitions")) {  // (files before demonstrations: none)
        detail::require_tensor_of<std::int64_t>(st, "trainer.demo_transitions", 2);
        const auto d = st.get<std::int64_t>("trainer.demo_transitions");
        require<IoError>(d[0] >= 0 && d[0] <= d[1] && d[1] <= detail::max_count, src,
                         ": tensor 'trainer.demo_transitions' is [", d[0], ", ", d[1],
                         "], not a range of replay indices");
        demo = {d[0], d[1]};
      }
      restore_agent(agent, agent_st, /*check_only=*/true);
      // the writer says whether it saved the replay (files without the key: whether its counters are there); a
      // file that says so and lacks a replay tensor is refused below
      const auto said = st.metadata().find("replay");
      with_replay = said != st.metadata().end() ? said->second == "yes"
                                                : st.contains("replay.counters.oldest") || st.contains("replay.counters");
      if (with_replay) {
        saved = read_replay(replay, st);
        require<IoError>(c[2] == 0 || saved.counters.newest >= 0, src, ": tensor 'trainer.started' says the run had "
                         "started, but the saved replay buffer has not");
      }
      if constexpr (CheckpointableEnvironment<Env>) {
        // (files of pprl before the environments' named states held them in one positional tensor,
        // envs.state, which is not read: such a run resumes with its environments restarting their episodes)
        if (with_replay && c[2] != 0 && st.contains("envs.count")) {
          env_state = VectorEnvState<Env>::read(StateReader(st, "envs."), envs.size());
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
    seconds_before_ = seconds;
    demo_first_ = demo[0];
    demo_end_ = demo[1];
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
  void load_envs(const EnvState& s, std::vector<Obs> observations)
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
  std::vector<Obs> current_observations() const {
    std::vector<Obs> o;
    o.reserve(envs.size());
    for (const auto& r : envs.current()) o.push_back(r.observation);
    return o;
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
  Demonstrator demonstrator_;
  std::int64_t demo_first_ = 0, demo_end_ = 0;  // the replay indices of the demonstrator's transitions
  ObsBatch<Obs::cloud_width, Obs::state_dim> obs_;
  typename ReplayT::Batch batch_;
  std::deque<typename VectorEnv<Env>::Episode> recent_;
  std::int64_t episodes_ = 0, last_eval_step_ = -1, steps_at_start_ = 0;
  double debt_ = 0.0;
  double seconds_before_ = 0.0;  // training seconds of the run() calls before this one (and of earlier pieces)
  bool running_ = false;
  bool started_ = false, resumed_ = false, replay_started_ = false;
  Clock::time_point start_{};
  TimeBreakdown timing_;
  double scratch_time_ = 0;  // the time of the observers that count as "other" (logs, progress)
  CsvLog<Trainer> csv_;
  ReplicaCheck<Trainer> replicas_;
  PeriodicEvaluation<Trainer> evaluation_;
  PeriodicCheckpoints<Trainer> checkpoints_;
  ConsoleProgress<Trainer> console_;
  std::vector<Observer*> observers_;
};

}  // namespace pprl::rl
