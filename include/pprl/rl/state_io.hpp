#pragma once
// Named state in checkpoint files: TensorArchive collects the tensors a checkpoint writes; StateWriter and
// StateReader let a component (an environment, for example) save and restore its own state as named fields under
// a prefix ("envs.0.theta"), next to its own code, instead of positional vectors. A reader checks each field as it
// reads it (present, of its dtype and size, finite, in range) and refuses a bad one with an IoError that names the
// file and the tensor.
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <deque>
#include <filesystem>
#include <map>
#include <span>
#include <string>
#include <utility>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/random.hpp"
#include "pprl/io/safetensors.hpp"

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
}  // namespace detail

/// Writes a component's named fields under a prefix (fields "theta" under "envs.0." are the tensors
/// "envs.0.theta"); sub("camera") writes under "envs.0.camera.".
class StateWriter {
 public:
  StateWriter(TensorArchive& ar, std::string prefix) : ar_(&ar), prefix_(std::move(prefix)) {}
  void real(const std::string& name, double v) const { ar_->add_copy<double>(prefix_ + name, {v}); }
  void reals(const std::string& name, std::span<const double> v) const {
    ar_->add_copy<double>(prefix_ + name, std::vector<double>(v.begin(), v.end()));
  }
  void integer(const std::string& name, std::int64_t v) const { ar_->add_copy<std::int64_t>(prefix_ + name, {v}); }
  void integers(const std::string& name, std::span<const std::int64_t> v) const {
    ar_->add_copy<std::int64_t>(prefix_ + name, std::vector<std::int64_t>(v.begin(), v.end()));
  }
  /// 64 bits kept exactly (a seed counter, for example), as an int64 of the same bits.
  void bits(const std::string& name, std::uint64_t v) const { integer(name, static_cast<std::int64_t>(v)); }
  void rng(const std::string& name, const Rng::State& s) const {
    std::vector<std::int64_t> v;
    for (auto w : s.pack()) v.push_back(static_cast<std::int64_t>(w));
    ar_->add_copy<std::int64_t>(prefix_ + name, std::move(v));
  }
  StateWriter sub(const std::string& name) const { return {*ar_, prefix_ + name + "."}; }
  const std::string& prefix() const { return prefix_; }

 private:
  TensorArchive* ar_;
  std::string prefix_;
};

/// Reads what a StateWriter wrote under the same prefix, checking each field: a missing tensor, another dtype or
/// size, a value that is not finite or out of range, is an IoError naming the file and the tensor.
class StateReader {
 public:
  StateReader(const io::SafeTensors& st, std::string prefix) : st_(&st), prefix_(std::move(prefix)) {}
  bool has(const std::string& name) const { return st_->contains(prefix_ + name); }
  /// A finite real.
  double real(const std::string& name) const { return reals(name, 1)[0]; }
  /// n finite reals (n < 0: any number).
  std::vector<double> reals(const std::string& name, std::int64_t n) const {
    detail::require_tensor_of<double>(*st_, prefix_ + name, n);
    require_vector(name);
    auto v = st_->get<double>(prefix_ + name);
    for (std::size_t i = 0; i < v.size(); ++i)
      if (!std::isfinite(v[i])) fail(name, n == 1 ? "" : pprl::detail::cat(" entry ", i), " is not finite");
    return v;
  }
  /// An integer in [lo, hi].
  std::int64_t integer(const std::string& name, std::int64_t lo, std::int64_t hi) const {
    return integers(name, 1, lo, hi)[0];
  }
  /// n integers (n < 0: any number), each in [lo, hi].
  std::vector<std::int64_t> integers(const std::string& name, std::int64_t n, std::int64_t lo, std::int64_t hi) const {
    detail::require_tensor_of<std::int64_t>(*st_, prefix_ + name, n);
    require_vector(name);
    auto v = st_->get<std::int64_t>(prefix_ + name);
    for (std::size_t i = 0; i < v.size(); ++i)
      if (v[i] < lo || v[i] > hi)
        fail(name, n == 1 ? "" : pprl::detail::cat(" entry ", i), " is ", v[i], ", outside [", lo, ", ", hi, "]");
    return v;
  }
  std::uint64_t bits(const std::string& name) const {
    detail::require_tensor_of<std::int64_t>(*st_, prefix_ + name, 1);
    return static_cast<std::uint64_t>(st_->get<std::int64_t>(prefix_ + name)[0]);
  }
  /// A generator state that Rng::set_state accepts.
  Rng::State rng(const std::string& name) const { return detail::read_rng(*st_, prefix_ + name).state(); }
  StateReader sub(const std::string& name) const { return {*st_, prefix_ + name + "."}; }
  const std::string& prefix() const { return prefix_; }
  const std::string& source() const { return st_->source(); }
  /// Throws the IoError for field `name`: "<file>: tensor '<prefix><name>'<parts...>".
  template <class... Parts>
  [[noreturn]] void fail(const std::string& name, const Parts&... parts) const {
    throw IoError(pprl::detail::cat(st_->source(), ": tensor '", prefix_, name, "'", parts...));
  }

 private:
  // fields are written as vectors (one dimension); another shape is not one of them
  void require_vector(const std::string& name) const {
    const auto& shape = st_->info(prefix_ + name).shape;
    if (shape.size() != 1) fail(name, " has ", shape.size(), " dimensions, expected 1");
  }
  const io::SafeTensors* st_;
  std::string prefix_;
};

}  // namespace pprl::rl
