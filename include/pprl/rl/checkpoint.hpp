#pragma once
// Checkpoints of an agent, as safetensors files written atomically (a temporary file, then a rename: a crash
// during a save leaves the previous file intact):
//   the inference policy  encoder.* and actor.* parameters and the encoder's BatchNorm buffers, small, loadable by
//                         a deployment program (InferencePolicy) or by PyTorch users;
//   the training state    every network and target, the Adam moments and step counts, log alpha, every random
//                         generator, the caller's counters and, optionally, the replay buffer and the
//                         environments, so that training resumes bit-identically.
// Loading checks every name, size and value before anything is changed: the counters and generators, the agent's
// values (finite, Adam's second moments >= 0), the replay buffer's invariants (ReplayBuffer::check) and the
// environments' named states; a damaged file is an IoError naming the tensor, and the objects stay as they were.
#include <cmath>
#include <cstring>
#include <deque>
#include <filesystem>
#include <functional>
#include <map>
#include <string>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/io/state_dict.hpp"
#include "pprl/rl/sac.hpp"
#include "pprl/rl/state_io.hpp"

namespace pprl::rl {

/// Saves the inference policy (encoder + actor) of an agent, with `extra` metadata beside pprl's own (a program's
/// settings of the run, for example, so that the file says how to rebuild what it was trained for).
template <class SacT>
void save_policy(SacT& sac, const std::filesystem::path& path, const std::map<std::string, std::string>& extra = {}) {
  TensorArchive ar;
  auto add = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    ar.add<T>(name, t.shape, t.value.data());
  };
  sac.for_each_policy_param(add);
  sac.for_each_policy_buffer(add);
  std::map<std::string, std::string> meta = extra;
  meta["format"] = "pt";
  meta["pprl"] = "policy";
  meta["action_dim"] = std::to_string(SacT::A);
  meta["embedding_width"] = std::to_string(SacT::E);
  ar.save(path, meta);
}

/// The deployable policy: encoder and actor, acting deterministically (tanh of the mean) or by sampling.
template <RlEncoder EncoderT, int ActionDim, class ActorHead = PaperHead>
struct InferencePolicy {
  using T = typename EncoderT::T;
  static constexpr int A = ActionDim, E = EncoderT::output_width;
  using Actor = typename ActorHead::template Net<T, E, 2 * A>;
  using Obs = ObsBatch<EncoderT::cloud_width, EncoderT::state_dim>;
  EncoderT encoder;
  Actor actor;

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    encoder.for_each_param(f, prefix + "encoder.");
    actor.for_each_param(f, prefix + "actor.");
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    encoder.for_each_buffer(f, prefix + "encoder.");
  }
  /// Loads a file written by save_policy (strict: every name and shape must match).
  void load(const std::filesystem::path& path) { io::load_state_dict(*this, path, /*strict=*/true); }

  /// Actions [B, A] (eval mode).
  void act(const Obs& obs, nn::Out<T> actions, ActMode mode = ActMode::deterministic, Rng* noise = nullptr) {
    const Eigen::Index B = obs.size();
    nn::MatMap<T> emb = w_emb_.view(B, E), params = w_params_.view(B, 2 * A);
    encoder.forward(obs, emb, nn::Mode::eval, nullptr);
    actor.forward(emb, params, nn::Mode::eval);
    Rng none(0);
    TanhGaussian<A, T>::act(params, noise ? *noise : none, mode, 0.0, actions);
  }

 private:
  nn::Workspace<T> w_emb_, w_params_;
};

/// Adds an agent's training state to an archive: networks, buffers, optimiser moments, generators.
template <class SacT>
void archive_agent(SacT& sac, TensorArchive& ar) {
  auto add = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    ar.add<T>("agent." + name, t.shape, t.value.data());
  };
  sac.for_each_param(add);
  sac.for_each_buffer(add);
  sac.for_each_rng([&](const std::string& name, Rng& r) { ar.add_rng("rng." + name, r); });
  sac.for_each_optimizer([&](const std::string& oname, auto& opt, auto&& visit) {
    using O = std::decay_t<decltype(opt)>;
    ar.add_copy<std::int64_t>(oname + ".step", {opt.steps()});
    std::size_t i = 0;
    visit([&](const std::string& pname, auto& p) {
      using T = typename std::decay_t<decltype(p.value)>::Scalar;
      for (std::size_t k = 0; k < O::slot_names.size(); ++k)  // each slot of the optimiser's per-parameter state
        if (i < opt.slot(k).size())
          ar.add<T>(oname + "." + std::string(O::slot_names[k]) + "." + pname, p.shape, opt.slot(k)[i].data());
      ++i;
    });
  });
  ar.add_copy<std::int64_t>("agent.updates", {sac.updates});
}

/// Restores what archive_agent wrote. check_only: verifies names, sizes and values without changing anything
/// (every value finite, the optimisers' non-negative slots (Adam's second moments) >= 0, the step and update counts in [0, 2^62], the generators
/// valid); the restore itself expects a file that passed the check.
template <class SacT>
void restore_agent(SacT& sac, const io::SafeTensors& st, bool check_only) {
  auto finite = [&](const std::string& name, const auto& v, bool non_negative) {
    for (std::size_t i = 0; i < v.size(); ++i)
      if (!std::isfinite(v[i]) || (non_negative && v[i] < 0))
        throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' entry ", i, " is ", v[i],
                                        non_negative ? ", expected a finite value >= 0" : ", not finite"));
  };
  auto param = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    detail::require_tensor(st, "agent." + name, t.value.size());
    const auto v = st.get<T>("agent." + name);
    if (check_only)
      finite("agent." + name, v, false);
    else
      std::copy(v.begin(), v.end(), t.value.data());
  };
  sac.for_each_param(param);
  sac.for_each_buffer(param);
  sac.for_each_rng([&](const std::string& name, Rng& r) {
    const Rng saved = detail::read_rng(st, "rng." + name);
    if (!check_only) r = saved;
  });
  sac.for_each_optimizer([&](const std::string& oname, auto& opt, auto&& visit) {
    using O = std::decay_t<decltype(opt)>;
    using T = typename O::Scalar;
    const std::int64_t steps = detail::read_count(st, oname + ".step");
    std::array<std::vector<nn::Mat<T>>, O::slot_names.size()> slots;
    visit([&](const std::string& pname, auto& p) {
      if (steps == 0) return;
      for (std::size_t k = 0; k < O::slot_names.size(); ++k) {
        if (!opt.slot_kept(k)) continue;  // (an Sgd without momentum keeps no buffer)
        const std::string name = oname + "." + std::string(O::slot_names[k]) + "." + pname;
        detail::require_tensor(st, name, p.value.size());
        const auto v = st.get<T>(name);
        if (check_only) {
          finite(name, v, O::slot_non_negative(k));
          continue;
        }
        nn::Mat<T> m(p.value.rows(), p.value.cols());
        std::copy(v.begin(), v.end(), m.data());
        slots[k].push_back(std::move(m));
      }
    });
    if (!check_only) {
      for (std::size_t k = 0; k < O::slot_names.size(); ++k) opt.slot(k) = std::move(slots[k]);
      opt.set_steps(steps);
    }
  });
  const std::int64_t updates = detail::read_count(st, "agent.updates");
  if (!check_only) sac.updates = updates;
}

/// Adds a replay buffer (all its arrays, counters and generator) to an archive.
template <class ReplayT>
void archive_replay(ReplayT& replay, TensorArchive& ar) {
  replay.for_each_array([&](const char* name, auto& vec) {
    using V = typename std::decay_t<decltype(vec)>::value_type;
    ar.add<V>(std::string("replay.") + name, {static_cast<std::int64_t>(vec.size())}, vec.data());
  });
  auto counters = replay.counters();
  counters.for_each([&](const char* name, std::int64_t v) { ar.add_copy<std::int64_t>(std::string("replay.counters.") + name, {v}); });
  ar.add_rng("replay.rng", replay.rng());
}
/// Reads what archive_replay wrote into a ReplayT::Saved, checked against the buffer (names, dtypes, sizes and
/// every invariant of ReplayBuffer::check); the buffer itself is not changed. Take it with replay.swap(saved).
template <class ReplayT>
typename ReplayT::Saved read_replay(const ReplayT& replay, const io::SafeTensors& st) {
  typename ReplayT::Saved saved;
  if (st.contains("replay.counters") && !st.contains("replay.counters.oldest")) {
    // files before the named counters: the six in one tensor, in the order of Counters::for_each
    detail::require_tensor_of<std::int64_t>(st, "replay.counters", 6);
    const auto v = st.get<std::int64_t>("replay.counters");
    std::size_t i = 0;
    saved.counters.for_each([&](const char*, std::int64_t& c) { c = v[i++]; });
  } else {
    saved.counters.for_each([&](const char* name, std::int64_t& c) {
      const std::string key = std::string("replay.counters.") + name;
      detail::require_tensor_of<std::int64_t>(st, key, 1);
      c = st.get<std::int64_t>(key)[0];
    });
  }
  saved.rng = detail::read_rng(st, "replay.rng");
  saved.for_each_array([&](const char* name, auto& vec) {
    using V = typename std::decay_t<decltype(vec)>::value_type;
    const std::string key = std::string("replay.") + name;
    const bool fixed = ReplayT::fixed_size_array(name);
    detail::require_tensor_of<V>(st, key, fixed ? replay.saved_size(name) : -1);
    if (!fixed)
      require<IoError>(st.info(key).numel() <= replay.saved_size(name), st.source(), ": replay tensor '", name, "' has ",
                       st.info(key).numel(), " values, more than the buffer's ", replay.saved_size(name),
                       " (3 x its point capacity)");
    vec = st.get<V>(key);
  });
  replay.check(saved, st.source());
  return saved;
}
/// Restores what archive_replay wrote (everything is checked before the buffer changes).
template <class ReplayT>
void restore_replay(ReplayT& replay, const io::SafeTensors& st) {
  auto saved = read_replay(replay, st);
  replay.swap(saved);
}

}  // namespace pprl::rl
