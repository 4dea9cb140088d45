#pragma once
// Module checkpoints as safetensors under PyTorch's state_dict names: every parameter and buffer a module
// visits (for_each_param / for_each_buffer) is saved and loaded by name. Loading is strict: a missing tensor,
// a tensor of another shape (the message names the parameter and both shapes) or, with strict, a tensor the
// module does not have are errors, and nothing is changed in the module unless every check passes.
// PyTorch's BatchNorm counters (*.num_batches_tracked) are accepted and ignored (pprl does not use them).
#include <filesystem>
#include <set>
#include <string>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::io {

namespace detail {
inline bool ignored_key(const std::string& name) {
  const std::string suffix = "num_batches_tracked";
  return name.size() >= suffix.size() && name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace detail

/// Loads the module's parameters and buffers from a parsed file (see the header comment for the checks).
template <class Module>
void load_state_dict(Module& m, const SafeTensors& st, bool strict = true) {
  std::set<std::string> used;
  // First pass: check everything, so that a bad file leaves the module untouched.
  auto check = [&](const std::string& name, const auto& t) {
    if (!st.contains(name))
      throw IoError(pprl::detail::cat(st.source(), ": checkpoint has no tensor '", name, "' (the model needs shape ",
                                      shape_string(t.shape), ")"));
    const TensorInfo& info = st.info(name);
    if (info.shape != t.shape)
      throw ShapeError(pprl::detail::cat(st.source(), ": parameter '", name, "' has shape ", shape_string(info.shape),
                                         " in the checkpoint, the model expects ", shape_string(t.shape)));
    if (info.dtype != DType::F32 && info.dtype != DType::F64)
      throw IoError(pprl::detail::cat(st.source(), ": parameter '", name, "' has dtype ", dtype_name(info.dtype),
                                      ", expected a floating-point type"));
    used.insert(name);
  };
  m.for_each_param([&](const std::string& name, auto& p) { check(name, p); });
  m.for_each_buffer([&](const std::string& name, auto& b) { check(name, b); });
  if (strict)
    for (const auto& name : st.names())
      if (!used.count(name) && !detail::ignored_key(name))
        throw IoError(pprl::detail::cat(st.source(), ": checkpoint tensor '", name, "' is not part of the model"));
  auto assign = [&](const std::string& name, auto& t) {
    using T = typename std::decay_t<decltype(t.value)>::Scalar;
    const auto v = st.get<T>(name);
    std::copy(v.begin(), v.end(), t.value.data());
  };
  m.for_each_param([&](const std::string& name, auto& p) { assign(name, p); });
  m.for_each_buffer([&](const std::string& name, auto& b) { assign(name, b); });
}

/// Loads a checkpoint file into the module.
template <class Module>
void load_state_dict(Module& m, const std::filesystem::path& path, bool strict = true) {
  load_state_dict(m, SafeTensors::load(path), strict);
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
