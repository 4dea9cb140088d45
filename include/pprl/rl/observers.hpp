#pragma once
// What the training loop does besides acting, storing and updating, as observers of the loop (in the manner
// of rl-tools' loop steps: each one a small piece with its own state, called by the core loop at fixed points).
// Trainer runs the built-in ones in this order, then any the caller adds:
//   CsvLog              eval.csv and losses.csv (the columns of logs.hpp)
//   ReplicaCheck        over ranks: the replicas' fingerprints compared every log_every steps
//   PeriodicEvaluation  an evaluation every eval_every steps and at the end
//   PeriodicCheckpoints the training state and the policy every checkpoint_every steps and at the end
//   ConsoleProgress     a one-line display on a terminal, plain lines otherwise, a line per evaluation
// An observer is told when run() starts, after each SAC update, after each loop step (with the step count
// before it), after each evaluation and when run() ends. Over ranks every rank calls every observer at the same
// points (an observer that talks to the other ranks, as ReplicaCheck and the evaluations do, relies on it);
// the ones that write or print do so on rank 0 only (Trainer::leader()), so an error there (a log that cannot be
// written) is rank 0's alone: end the job then (mpi::abort_job, as examples/dart/train.cpp does), since the other
// ranks wait in the next collective.
#include <unistd.h>

#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <system_error>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/rl/distributed.hpp"
#include "pprl/rl/evaluation.hpp"
#include "pprl/rl/logs.hpp"
#include "pprl/rl/sac.hpp"
#include "pprl/rl/trainer_config.hpp"

namespace pprl::rl {

/// An observer of a Trainer's loop (see the header comment). Every hook does nothing unless overridden.
template <class TrainerT>
class TrainingObserver {
 public:
  virtual ~TrainingObserver() = default;
  /// Where the time of this observer's hooks counts in the run's TimeBreakdown (nullptr: "other").
  virtual double TimeBreakdown::*time_slot() const { return nullptr; }
  virtual void on_start(TrainerT&) {}
  /// After each update, on the learner's thread; with TrainerConfig::overlap_acting the actor thread may be
  /// stepping the environments meanwhile (read trainer.envs in on_step, not here).
  virtual void on_update(TrainerT&, const UpdateInfo&) {}
  /// After a loop step: the step count went from `before` to trainer.env_steps.
  virtual void on_step(TrainerT&, std::int64_t /*before*/) {}
  virtual void on_evaluation(TrainerT&, const EvalResult&) {}
  virtual void on_end(TrainerT&) {}
};

/// The mean of the updates' measurements since the last reset.
struct UpdateMeans {
  UpdateInfo sum, last;
  std::int64_t n = 0;
  void add(const UpdateInfo& u) {
    sum.critic_loss += u.critic_loss;
    sum.actor_loss += u.actor_loss;
    sum.alpha_loss += u.alpha_loss;
    sum.alpha += u.alpha;
    sum.aux_loss += u.aux_loss;
    sum.q_mean += u.q_mean;
    sum.log_prob_mean += u.log_prob_mean;
    ++n;
    last = u;
  }
  UpdateInfo mean() const {
    const double d = n > 0 ? static_cast<double>(n) : 1.0;
    return {sum.critic_loss / d, sum.actor_loss / d, sum.alpha_loss / d, sum.alpha / d, sum.aux_loss / d,
            sum.q_mean / d,      sum.log_prob_mean / d};
  }
  void reset() {
    sum = UpdateInfo{};
    n = 0;
  }
};

/// Writes TrainerConfig::eval_csv (a row per evaluation) and loss_csv (a row per log_every steps) on rank 0; a
/// resumed run appends to the files it finds, after dropping their rows past the step it resumed at (the rows of
/// a piece that went on after its last checkpoint and was stopped: the resumed run writes those steps again).
template <class TrainerT>
class CsvLog : public TrainingObserver<TrainerT> {
 public:
  void on_start(TrainerT& t) override {
    if (!t.leader()) return;
    open(eval_, t.config.eval_csv, csv_header<EvalRow>(), t.resumed(), t.env_steps);
    open(loss_, t.config.loss_csv, csv_header<LossRow>(), t.resumed(), t.env_steps);
  }
  void on_update(TrainerT&, const UpdateInfo& u) override { means_.add(u); }
  void on_step(TrainerT& t, std::int64_t before) override {
    if (!crossed(before, t.env_steps, t.config.log_every)) return;
    if (loss_.is_open()) {
      const UpdateInfo m = means_.mean();
      const auto [rr, rs] = t.recent();
      const LossRow row{t.env_steps, t.agent.updates, m.critic_loss, m.actor_loss, m.alpha_loss, m.alpha, m.aux_loss,
                        m.q_mean, m.log_prob_mean, rr, rs, t.steps_per_second()};
      loss_ << csv_line(row);
      loss_.flush();
    }
    means_.reset();
  }
  void on_evaluation(TrainerT& t, const EvalResult& res) override {
    if (!eval_.is_open()) return;
    const EvalRow row{t.env_steps,       t.agent.updates, t.training_seconds(), res.ret.mean,
                      res.ret.low,       res.ret.high,    res.success.mean, static_cast<std::int64_t>(res.returns.size()),
                      res.success.low,   res.success.high};
    eval_ << csv_line(row);
    eval_.flush();
  }

 private:
  static void open(std::ofstream& f, const std::string& path, const std::string& header, bool resumed,
                   std::int64_t resumed_at) {
    if (path.empty() || f.is_open()) return;
    // (an empty file: a run stopped before the header was written)
    const bool fresh = !resumed || !std::filesystem::exists(path) || std::filesystem::file_size(path) == 0;
    if (!fresh) {  // rows are appended only to a file of the same columns
      std::ifstream in(path);
      std::string first;
      std::getline(in, first);
      require<IoError>(first + '\n' == header, "Trainer: ", path, " has the header '", first, "', not this log's ('",
                       header.substr(0, header.size() - 1), "'): the resumed run would append rows of other columns "
                       "(move the file away, or log to another file)");
      drop_rows_after(in, path, header, resumed_at);
    }
    f.open(path, std::ios::out | (resumed ? std::ios::app : std::ios::trunc));
    require<IoError>(f.good(), "Trainer: cannot write ", path);
    if (fresh) f << header << std::flush;  // readers find the header before the first row
  }
  // keeps the rows (after the header, already read from `in`) whose first column, the step, is at most `step`; the
  // file is rewritten (atomically, io::write_file_atomic) only when a row goes, and a row whose step cannot be
  // read stops it with the line's number
  static void drop_rows_after(std::ifstream& in, const std::string& path, const std::string& header, std::int64_t step) {
    std::string kept = header, line;
    bool dropped = false;
    for (std::size_t n = 2; std::getline(in, line); ++n) {
      if (line.empty()) continue;
      const auto comma = line.find(',');
      std::int64_t at = 0;
      const char* end = line.data() + (comma == std::string::npos ? line.size() : comma);
      const auto [p, ec] = std::from_chars(line.data(), end, at);
      require<IoError>(ec == std::errc{} && p == end, "Trainer: ", path, " line ", n, " starts with '",
                       line.substr(0, comma), "', not a step number (the first column): the resumed run cannot tell "
                       "which rows are past its checkpoint");
      if (at > step) {
        dropped = true;
        continue;
      }
      kept += line + '\n';
    }
    in.close();
    if (dropped) io::write_file_atomic(path, std::vector<std::uint8_t>(kept.begin(), kept.end()));
  }
  std::ofstream eval_, loss_;
  UpdateMeans means_;
};

/// Over ranks: the replicas of the agent are compared (replica_hash) at the start and every log_every steps; a
/// mismatch ends the run on every rank with a DistributedError naming the ranks.
template <class TrainerT>
class ReplicaCheck : public TrainingObserver<TrainerT> {
 public:
  void on_start(TrainerT& t) override {
    if (t.world()) check_replicas(t.agent, *t.world(), pprl::detail::cat("at the start of training (step ", t.env_steps, ")"));
  }
  void on_step(TrainerT& t, std::int64_t before) override {
    if (t.world() && crossed(before, t.env_steps, t.config.log_every))
      check_replicas(t.agent, *t.world(), pprl::detail::cat("at step ", t.env_steps));
  }
};

/// An evaluation (Trainer::run_evaluation) every eval_every steps (0: none during the run), and one at the end
/// unless the last step was just evaluated.
template <class TrainerT>
class PeriodicEvaluation : public TrainingObserver<TrainerT> {
 public:
  double TimeBreakdown::*time_slot() const override { return &TimeBreakdown::evaluation; }
  void on_step(TrainerT& t, std::int64_t before) override {
    if (t.config.eval_every > 0 && crossed(before, t.env_steps, t.config.eval_every)) t.run_evaluation();
  }
  void on_end(TrainerT& t) override {
    if (!t.last_eval || t.evaluated_at() != t.env_steps) t.run_evaluation();
  }
};

/// The training state and the policy (Trainer::save_checkpoint) into checkpoint_dir every checkpoint_every
/// steps (0: only at the end) and at the end; nothing without a checkpoint_dir.
template <class TrainerT>
class PeriodicCheckpoints : public TrainingObserver<TrainerT> {
 public:
  double TimeBreakdown::*time_slot() const override { return &TimeBreakdown::checkpoints; }
  void on_step(TrainerT& t, std::int64_t before) override {
    if (!t.config.checkpoint_dir.empty() && t.config.checkpoint_every > 0 &&
        crossed(before, t.env_steps, t.config.checkpoint_every))
      t.save_checkpoint();
  }
  void on_end(TrainerT& t) override {
    if (!t.config.checkpoint_dir.empty()) t.save_checkpoint();
  }
};

/// Progress on standard output (rank 0, with TrainerConfig::progress): on a terminal a status line redrawn at
/// most four times a second; otherwise a plain status line every log_every steps; a line per evaluation.
template <class TrainerT>
class ConsoleProgress : public TrainingObserver<TrainerT> {
  using Clock = std::chrono::steady_clock;

 public:
  void on_start(TrainerT& t) override {
    on_ = t.config.progress && t.leader();
    tty_ = on_ && isatty(fileno(stdout));
  }
  void on_update(TrainerT&, const UpdateInfo& u) override { last_ = u; }
  void on_step(TrainerT& t, std::int64_t before) override {
    if (!on_) return;
    if (!tty_ && crossed(before, t.env_steps, t.config.log_every)) {
      std::printf("%s\n", status_line(t).c_str());
      std::fflush(stdout);
    }
    draw(t, false);
  }
  void on_evaluation(TrainerT& t, const EvalResult& res) override {
    if (!on_) return;
    if (tty_) std::printf("\r\x1b[K");
    std::printf("eval @ %lld steps: return %.1f [%.1f, %.1f] success %.2f (%zu episodes)\n",
                static_cast<long long>(t.env_steps), res.ret.mean, res.ret.low, res.ret.high, res.success.mean,
                res.returns.size());
    std::fflush(stdout);
  }
  void on_end(TrainerT& t) override {
    draw(t, true);
    if (tty_) std::printf("\n");
    std::fflush(stdout);
  }

  /// The status line: steps, speed, time left, the recent episodes' return and success, the last losses.
  std::string status_line(const TrainerT& t) const {
    const auto [rr, rs] = t.recent();
    const double sps = t.steps_per_second();
    const double eta = sps > 0 ? static_cast<double>(t.config.total_steps - t.env_steps) / sps : 0.0;
    char recent_buf[64] = "return -  success -";  // no episode has ended yet
    if (!std::isnan(rr)) std::snprintf(recent_buf, sizeof recent_buf, "return %.1f  success %.2f", rr, rs);
    char buf[320];
    std::snprintf(buf, sizeof buf, "step %lld/%lld  %.0f steps/s  ETA %dm%02ds  %s  Lq %.3g  Lpi %.3g  alpha %.3g%s",
                  static_cast<long long>(t.env_steps), static_cast<long long>(t.config.total_steps), sps,
                  static_cast<int>(eta) / 60, static_cast<int>(eta) % 60, recent_buf, last_.critic_loss,
                  last_.actor_loss, last_.alpha,
                  TrainerT::Agent::Encoder::has_aux ? (" aux " + std::to_string(last_.aux_loss)).c_str() : "");
    return buf;
  }

 private:
  void draw(const TrainerT& t, bool force) {
    if (!tty_) return;
    const auto now = Clock::now();
    if (!force && now - last_draw_ < std::chrono::milliseconds(250)) return;
    last_draw_ = now;
    std::printf("\r\x1b[K%s", status_line(t).c_str());
    std::fflush(stdout);
  }
  bool on_ = false, tty_ = false;
  UpdateInfo last_;
  Clock::time_point last_draw_{};
};

}  // namespace pprl::rl
