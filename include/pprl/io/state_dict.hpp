#pragma once
// Module checkpoints as safetensors under PyTorch's state_dict names: every parameter and buffer a module
// visits (for_each_param / for_each_buffer) is saved and loaded by name. Loading is strict: a missing tensor,
// a tensor of another shape (the message names the parameter and both shapes), a non-floating-point tensor or,
// with strict, a tensor the module does not have are errors. Every problem is found before any is reported:
// the message lists each model tensor the checkpoint lacks and each checkpoint tensor the model does not use
// (and each shape or dtype mismatch), one per line; nothing is changed in the module unless every check passes.
// PyTorch's BatchNorm counters (*.num_batches_tracked) are accepted and ignored (pprl does not use them).
// Checkpoints whose names differ from the module's (another model's prefixes) load through a NameMap.
#include <algorithm>
#include <cstddef>
#include <filesystem>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::io {

namespace detail {
inline bool ignored_key(const std::string& name) {
  const std::string suffix = "num_batches_tracked";
  return name.size() >= suffix.size() && name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0;
}
inline bool starts_with(const std::string& s, const std::string& prefix) {
  return s.size() >= prefix.size() && s.compare(0, prefix.size(), prefix) == 0;
}
/// When checkpoint key c and model key m end in the same dotted suffix of two or more components but differ
/// before it, the prefix rule (c's prefix -> m's prefix) that would match them; else nothing.
inline std::optional<std::pair<std::string, std::string>> prefix_rule_between(const std::string& c,
                                                                              const std::string& m) {
  std::size_t k = 0;
  while (k < c.size() && k < m.size() && c[c.size() - 1 - k] == m[m.size() - 1 - k]) ++k;
  for (; k > 0; --k) {
    const std::size_t pc = c.size() - k, pm = m.size() - k;
    if ((pc == 0 || c[pc - 1] == '.') && (pm == 0 || m[pm - 1] == '.')) break;
  }
  if (k == 0 || (k == c.size() && k == m.size())) return std::nullopt;
  if (c.find('.', c.size() - k) == std::string::npos) return std::nullopt;  // one component ("weight") is no evidence
  return std::make_pair(c.substr(0, c.size() - k), m.substr(0, m.size() - k));
}
}  // namespace detail

/// Renames checkpoint keys to model keys: the direction is always CHECKPOINT name -> MODEL name (what the file
/// calls a tensor -> what the module's for_each_param / for_each_buffer calls it). A checkpoint key is mapped
///   1. by an exact rule (rename) if one names it, else
///   2. by the longest matching prefix rule (prefix: the checkpoint prefix is replaced by the model prefix), else
///   3. kept as it is.
/// Keys under a skip prefix are left out of the checkpoint entirely (not loaded, not reported as unused even
/// when strict), e.g. the critic of a whole-agent checkpoint when loading only the encoder.
///
///   NameMap map;
///   map.prefix("gpt_encoder.transformer_encoder.", "transformer_encoder.")   // reference PPRL+Aux blocks
///      .rename("head.weight", "prediction_head.weight")
///      .skip("critic.");
///   pprl::io::load_state_dict(model, "checkpoint.safetensors", map);
///
/// A std::map<std::string, std::string> of exact renames (checkpoint key -> model key) converts to a NameMap.
class NameMap {
 public:
  NameMap() = default;
  /// Exact renames, checkpoint key -> model key.
  NameMap(const std::map<std::string, std::string>& exact) : exact_(exact) {}  // NOLINT: implicit on purpose

  /// Checkpoint key `from` is model key `to`.
  NameMap& rename(std::string from, std::string to) {
    exact_[std::move(from)] = std::move(to);
    return *this;
  }
  /// Checkpoint keys starting with `from` start with `to` in the model (the rest of the key is kept).
  NameMap& prefix(std::string from, std::string to) {
    prefixes_[std::move(from)] = std::move(to);
    return *this;
  }
  /// Checkpoint keys starting with `p` are left out.
  NameMap& skip(std::string p) {
    skips_.push_back(std::move(p));
    return *this;
  }

  /// Whether the checkpoint key is left out.
  bool skipped(const std::string& checkpoint_key) const {
    for (const auto& p : skips_)
      if (detail::starts_with(checkpoint_key, p)) return true;
    return false;
  }
  /// The model key of a checkpoint key (see the class comment for the order of the rules).
  std::string operator()(const std::string& checkpoint_key) const {
    if (const auto it = exact_.find(checkpoint_key); it != exact_.end()) return it->second;
    const std::pair<const std::string, std::string>* best = nullptr;
    for (const auto& rule : prefixes_)
      if (detail::starts_with(checkpoint_key, rule.first) && (!best || rule.first.size() > best->first.size()))
        best = &rule;
    if (best) return best->second + checkpoint_key.substr(best->first.size());
    return checkpoint_key;
  }
  /// No rules at all (every key maps to itself).
  bool empty() const { return exact_.empty() && prefixes_.empty() && skips_.empty(); }

 private:
  std::map<std::string, std::string> exact_;
  std::map<std::string, std::string> prefixes_;
  std::vector<std::string> skips_;
};

/// Loads the module's parameters and buffers from a parsed file, renaming the checkpoint's keys with `names`
/// (checkpoint key -> model key; see NameMap). See the header comment for the checks. Throws ShapeError when
/// the only problems are shape mismatches, IoError otherwise; the message lists every problem.
template <class Module>
void load_state_dict(Module& m, const SafeTensors& st, const NameMap& names, bool strict = true) {
  const bool renaming = !names.empty();
  // model key -> checkpoint key, over the checkpoint's tensors that take part
  std::map<std::string, std::string> source_of;
  std::vector<std::string> problems;
  std::size_t n_missing = 0, n_unused = 0, n_shape = 0;
  for (const auto& key : st.names()) {
    if (names.skipped(key)) continue;
    const std::string model_key = names(key);
    if (detail::ignored_key(key) || detail::ignored_key(model_key)) continue;
    const auto [it, fresh] = source_of.emplace(model_key, key);
    if (!fresh)
      problems.push_back(pprl::detail::cat("checkpoint tensors '", it->second, "' and '", key,
                                           "' are both renamed to '", model_key, "'"));
  }
  // First pass: check everything, so that a bad file leaves the module untouched.
  std::set<std::string> used;
  auto check = [&](const std::string& name, const auto& t) {
    const auto src = source_of.find(name);
    if (src == source_of.end()) {
      ++n_missing;
      problems.push_back(pprl::detail::cat("checkpoint has no tensor '", name, "'", renaming ? " after renaming" : "",
                                           " (the model needs shape ", shape_string(t.shape), ")"));
      return;
    }
    used.insert(name);
    const std::string& key = src->second;
    const std::string from = key == name ? "" : pprl::detail::cat(" (checkpoint tensor '", key, "')");
    const TensorInfo& info = st.info(key);
    if (info.shape != t.shape) {
      ++n_shape;
      problems.push_back(pprl::detail::cat("parameter '", name, "' has shape ", shape_string(info.shape),
                                           " in the checkpoint, the model expects ", shape_string(t.shape), from));
    }
    if (info.dtype != DType::F32 && info.dtype != DType::F64)
      problems.push_back(pprl::detail::cat("parameter '", name, "' has dtype ", dtype_name(info.dtype),
                                           ", expected a floating-point type", from));
  };
  m.for_each_param([&](const std::string& name, auto& p) { check(name, p); });
  m.for_each_buffer([&](const std::string& name, auto& b) { check(name, b); });
  std::vector<std::string> missing_keys, unused_keys;  // for the prefix-rule hints
  m.for_each_param([&](const std::string& name, auto&) {
    if (!source_of.count(name)) missing_keys.push_back(name);
  });
  m.for_each_buffer([&](const std::string& name, auto&) {
    if (!source_of.count(name)) missing_keys.push_back(name);
  });
  if (strict)
    for (const auto& [model_key, key] : source_of)
      if (!used.count(model_key)) {
        unused_keys.push_back(key);
        ++n_unused;
        problems.push_back(pprl::detail::cat("checkpoint tensor '", key, "' is not part of the model",
                                             key == model_key ? "" : pprl::detail::cat(" (renamed to '", model_key, "')"),
                                             ", shape ", shape_string(st.info(key).shape)));
      }
  if (!problems.empty()) {
    const std::size_t n_other = problems.size() - n_missing - n_unused - n_shape;
    std::string counts;
    auto count = [&](std::size_t n, const char* one, const char* many) {
      if (!n) return;
      counts += pprl::detail::cat(counts.empty() ? "" : ", ", n, " ", n == 1 ? one : many);
    };
    count(n_missing, "model tensor missing from the checkpoint", "model tensors missing from the checkpoint");
    count(n_unused, "checkpoint tensor not used by the model", "checkpoint tensors not used by the model");
    count(n_shape, "shape mismatch", "shape mismatches");
    count(n_other, "other problem", "other problems");
    std::string msg = pprl::detail::cat(st.source(), ": the checkpoint does not match the model (", counts, "):");
    for (const auto& p : problems) msg += "\n  " + p;
    // Prefix rules that would pair a missing model key with an unused checkpoint key, most pairs first.
    std::map<std::pair<std::string, std::string>, std::size_t> rules;
    for (const auto& mk : missing_keys)
      for (const auto& ck : unused_keys)
        if (const auto rule = detail::prefix_rule_between(ck, mk)) ++rules[*rule];
    std::vector<std::pair<std::size_t, std::pair<std::string, std::string>>> ranked;
    for (const auto& [rule, n] : rules) ranked.emplace_back(n, rule);
    std::stable_sort(ranked.begin(), ranked.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
    for (std::size_t i = 0; i < ranked.size() && i < 3; ++i)
      msg += pprl::detail::cat("\n  hint: NameMap().prefix(\"", ranked[i].second.first, "\", \"",
                               ranked[i].second.second, "\") would pair ", ranked[i].first, " of these keys");
    if (n_shape == problems.size()) throw ShapeError(msg);
    throw IoError(msg);
  }
  auto assign = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    const auto v = st.get<T>(source_of.at(name));
    std::copy(v.begin(), v.end(), t.value.data());
  };
  m.for_each_param([&](const std::string& name, auto& p) { assign(name, p); });
  m.for_each_buffer([&](const std::string& name, auto& b) { assign(name, b); });
}

/// Loads the module's parameters and buffers from a parsed file under the module's own names.
template <class Module>
void load_state_dict(Module& m, const SafeTensors& st, bool strict = true) {
  load_state_dict(m, st, NameMap{}, strict);
}

/// Loads a checkpoint file into the module.
template <class Module>
void load_state_dict(Module& m, const std::filesystem::path& path, bool strict = true) {
  load_state_dict(m, SafeTensors::load(path), NameMap{}, strict);
}

/// Loads a checkpoint file into the module, renaming its keys (checkpoint key -> model key) with `names`.
template <class Module>
void load_state_dict(Module& m, const std::filesystem::path& path, const NameMap& names, bool strict = true) {
  load_state_dict(m, SafeTensors::load(path), names, strict);
}

/// Saves the module's parameters and buffers (float32 or float64 as the module holds them) atomically.
template <class Module>
void save_state_dict(Module& m, const std::filesystem::path& path,
                     const std::map<std::string, std::string>& metadata = {{"format", "pt"}}) {
  std::vector<TensorRef> refs;
  auto add = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    refs.push_back(TensorRef::of<T>(name, t.shape, t.value.data()));
  };
  m.for_each_param(add);
  m.for_each_buffer(add);
  save_safetensors(path, refs, metadata);
}

}  // namespace pprl::io
