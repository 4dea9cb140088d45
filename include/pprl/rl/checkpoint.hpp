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
// environments' saved layout; a damaged file is an IoError naming the tensor, and the objects stay as they were.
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

namespace pprl::rl {

/// Collects tensors to write: pointers to live data, or owned copies of computed values.
class TensorArchive {
 public:
  template <class T>
  void add(const std::string& name, std::vector<std::int64_t> shape, const T* data) {
    refs_.push_back(io::TensorRef::of<T>(name, std::move(shape), data));
  }
  template <class T>
  void add_copy(const std::string& name, std::vector<T> values) {
    auto& buf = owned_.emplace_back(values.size() * sizeof(T));
    if (!values.empty()) std::memcpy(buf.data(), values.data(), buf.size());
    refs_.push_back(io::TensorRef::of<T>(name, {static_cast<std::int64_t>(values.size())},
                                         reinterpret_cast<const T*>(buf.data())));
  }
  void add_rng(const std::string& name, const Rng& rng) {
    std::vector<std::int64_t> v;
    for (auto w : rng.state().pack()) v.push_back(static_cast<std::int64_t>(w));
    add_copy(name, std::move(v));
  }
  /// Writes the file atomically.
  void save(const std::filesystem::path& path, const std::map<std::string, std::string>& metadata) const {
    io::save_safetensors(path, refs_, metadata);
  }

 private:
  std::vector<io::TensorRef> refs_;
  std::deque<std::vector<std::uint8_t>> owned_;
};

namespace detail {
/// The largest step and update count a training state may hold (counts far below overflow).
inline constexpr std::int64_t max_count = std::int64_t(1) << 62;

inline void require_tensor(const io::SafeTensors& st, const std::string& name, std::int64_t numel) {
  if (!st.contains(name))
    throw IoError(pprl::detail::cat(st.source(), ": the checkpoint has no tensor '", name, "'"));
  if (numel >= 0 && st.info(name).numel() != numel)
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' has ", st.info(name).numel(),
                                    " values, expected ", numel));
}
/// require_tensor, and the tensor's dtype is the one T is written as (no conversion on reading).
template <class T>
void require_tensor_of(const io::SafeTensors& st, const std::string& name, std::int64_t numel) {
  require_tensor(st, name, numel);
  if (st.info(name).dtype != io::dtype_of<T>())
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' has dtype ", io::dtype_name(st.info(name).dtype),
                                    ", expected ", io::dtype_name(io::dtype_of<T>())));
}
/// A count saved as a one-value tensor, in [0, max_count].
inline std::int64_t read_count(const io::SafeTensors& st, const std::string& name) {
  require_tensor_of<std::int64_t>(st, name, 1);
  const std::int64_t v = st.get<std::int64_t>(name)[0];
  if (v < 0 || v > max_count)
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' is ", v, ", outside [0, 2^62]"));
  return v;
}
inline Rng read_rng(const io::SafeTensors& st, const std::string& name) {
  constexpr std::size_t n = Rng::State::packed_size;
  require_tensor_of<std::int64_t>(st, name, static_cast<std::int64_t>(n));
  const auto v = st.get<std::int64_t>(name);
  std::array<std::uint64_t, n> s{};
  for (std::size_t i = 0; i < n; ++i) s[i] = static_cast<std::uint64_t>(v[i]);
  const Rng::State state = Rng::State::unpack(s);
  if ((s[0] | s[1] | s[2] | s[3]) == 0)
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name,
                                    "' holds the all-zero generator state (degenerate: it draws only zeros)"));
  if (s[5] > 1)
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' entry 5 (the cached-draw flag) is ", v[5],
                                    ", expected 0 or 1"));
  if (!state.valid())
    throw IoError(pprl::detail::cat(st.source(), ": tensor '", name, "' entry 4 (the cached normal draw) is not finite"));
  Rng r;
  r.set_state(state);
  return r;
}
/// Checks the layout VectorEnv::save_state writes for n environments: [n, the seed counter's bits, then per
/// environment its running return, episode length, state size and state], every number in range, nothing after.
inline void check_vector_env_state(std::span<const double> s, std::size_t n, const std::string& source) {
  auto fail = [&](const auto&... parts) {
    throw IoError(pprl::detail::cat(source, ": tensor 'envs.state' ", parts...));
  };
  if (s.size() < 2 || !(s[0] == static_cast<double>(n)))
    fail("is for ", s.empty() ? 0.0 : s[0], " environments, this vector has ", n);
  std::size_t p = 2;
  for (std::size_t i = 0; i < n; ++i) {
    if (s.size() - p < 3) fail("is truncated at environment ", i);
    if (!std::isfinite(s[p])) fail("entry ", p, " (the running return of environment ", i, ") is not finite");
    const double length = s[p + 1], size = s[p + 2];
    if (!(length >= 0.0 && length <= 0x1p53 && std::floor(length) == length))
      fail("entry ", p + 1, " (the episode length of environment ", i, ") is ", length,
           ", not a count");
    if (!(size >= 0.0 && size <= static_cast<double>(s.size() - p - 3) && std::floor(size) == size))
      fail("entry ", p + 2, " (the state size of environment ", i, ") is ", size, ", with ", s.size() - p - 3,
           " values left");
    p += 3 + static_cast<std::size_t>(size);
  }
  if (p != s.size()) fail("has ", s.size() - p, " values after the last environment's state");
}
}  // namespace detail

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
