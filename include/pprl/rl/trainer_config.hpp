#pragma once
// The training loop's settings (TrainerConfig) and where its time went (TimeBreakdown).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <map>
#include <string>

#include "pprl/core/error.hpp"
#include "pprl/rl/distributions.hpp"

namespace pprl::rl {

/// The loop's settings (environment steps count every environment's step). The defaults are the reference's
/// PPRL run (docs/reference.md section 6): 1 M steps, 10,000 warm-up steps acting with a fixed std of 0.75,
/// batch 512 at a replay ratio of 64 (0.125 updates per step), 100 stochastic evaluation episodes every 20,000
/// steps. Small tasks set their own (examples/train_pendulum.cpp uses the zoo's Pendulum settings).
struct TrainerConfig {
  std::int64_t total_steps = 1000000;  ///< environment steps to train for
  std::int64_t warmup_steps = 10000;   ///< steps before the first update, acting with warmup_mode
  /// steps at the start acted by the trainer's demonstrator (Trainer::set_demonstrator: e.g. a scripted solver
  /// that reads a simulator's true state) instead of the warm-up policy; their transitions go into the replay
  /// like any other. They count toward total_steps and, while below warmup_steps, toward the warm-up (with
  /// demo_steps > warmup_steps the updates begin while the demonstrator still acts). 0: none.
  std::int64_t demo_steps = 0;
  /// the share of each update's batch drawn from the demonstrations' transitions (spread evenly over its rows),
  /// the rest uniformly from the whole replay (RLPD's symmetric sampling: 0.5); 0: every row uniform from the
  /// whole replay, the demonstrations among them
  double demo_share = 0.0;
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

  /// The updates a run makes from 0 to total_steps environment steps: updates_per_step per step after the
  /// warm-up, (total_steps - warmup_steps) * updates_per_step rounded down (the length of a learning-rate
  /// schedule over the run, SacConfig::lr_schedule).
  std::int64_t planned_updates() const {
    const double steps = static_cast<double>(std::max<std::int64_t>(0, total_steps - warmup_steps));
    return static_cast<std::int64_t>(std::floor(steps * updates_per_step + 1e-9));
  }

  void validate() const {
    require(total_steps >= 0 && warmup_steps >= 0 && demo_steps >= 0, "TrainerConfig: step counts must be >= 0");
    require(batch_size > 0, "TrainerConfig: batch_size must be positive");
    require(demo_share >= 0.0 && demo_share <= 1.0, "TrainerConfig: demo_share must be in [0, 1], got ", demo_share);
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

/// Whether a step that took the count from `before` to `now` crossed a multiple of `every`.
inline bool crossed(std::int64_t before, std::int64_t now, std::int64_t every) { return before / every != now / every; }

}  // namespace pprl::rl
