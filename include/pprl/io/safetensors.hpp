#pragma once
// safetensors files: an 8-byte little-endian header length N, N bytes of JSON header
// {name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}}, then the raw
// little-endian data. The reader is strict: a truncated file, offsets outside the data, a byte count that does
// not match dtype x shape, overlapping or gapped tensors, unknown dtypes and malformed JSON are each a clear
// pprl::IoError naming the file (and the tensor). The writer writes to a temporary file and renames it, so a
// failed write never destroys the previous good file.
#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <numeric>
#include <string>
#include <type_traits>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/io/json.hpp"

namespace pprl::io {

static_assert(std::endian::native == std::endian::little, "pprl's safetensors code assumes a little-endian host");

/// Element types a safetensors file may hold (the ones pprl reads and writes).
enum class DType { F64, F32, I64, I32, U8, BOOL };

/// The dtype's name in the header.
inline const char* dtype_name(DType t) {
  switch (t) {
    case DType::F64: return "F64";
    case DType::F32: return "F32";
    case DType::I64: return "I64";
    case DType::I32: return "I32";
    case DType::U8: return "U8";
    case DType::BOOL: return "BOOL";
  }
  return "?";
}
/// Bytes per element.
inline std::size_t dtype_size(DType t) {
  switch (t) {
    case DType::F64:
    case DType::I64: return 8;
    case DType::F32:
    case DType::I32: return 4;
    case DType::U8:
    case DType::BOOL: return 1;
  }
  return 0;
}
/// The DType of a C++ element type.
template <class T>
constexpr DType dtype_of() {
  if constexpr (std::is_same_v<T, double>) return DType::F64;
  else if constexpr (std::is_same_v<T, float>) return DType::F32;
  else if constexpr (std::is_same_v<T, std::int64_t>) return DType::I64;
  else if constexpr (std::is_same_v<T, std::int32_t>) return DType::I32;
  else if constexpr (std::is_same_v<T, bool>) return DType::BOOL;
  else {
    static_assert(std::is_same_v<T, std::uint8_t>, "unsupported safetensors element type");
    return DType::U8;
  }
}

/// Formats a shape as [a, b, c].
inline std::string shape_string(const std::vector<std::int64_t>& shape) {
  std::string s = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (i) s += ", ";
    s += std::to_string(shape[i]);
  }
  return s + "]";
}

/// One tensor's entry in the header.
struct TensorInfo {
  DType dtype = DType::F32;
  std::vector<std::int64_t> shape;
  std::size_t begin = 0, end = 0;  // byte offsets into the data section
  std::int64_t numel() const {
    return std::accumulate(shape.begin(), shape.end(), std::int64_t(1), std::multiplies<>());
  }
};

/// A parsed safetensors file held in memory.
class SafeTensors {
 public:
  /// Reads and validates a file.
  static SafeTensors load(const std::filesystem::path& path) {
    std::ifstream in(path, std::ios::binary);
    if (!in) throw IoError(pprl::detail::cat("safetensors: cannot open '", path.string(), "'"));
    std::vector<std::uint8_t> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    return parse(std::move(bytes), path.string());
  }

  /// Validates an in-memory file; `source` names it in messages.
  static SafeTensors parse(std::vector<std::uint8_t> bytes, std::string source = "safetensors") {
    SafeTensors st;
    st.source_ = std::move(source);
    const std::string& src = st.source_;
    if (bytes.size() < 8)
      throw IoError(pprl::detail::cat(src, ": truncated: ", bytes.size(), " bytes, fewer than the 8-byte header length"));
    std::uint64_t n = 0;
    std::memcpy(&n, bytes.data(), 8);
    const std::uint64_t avail = bytes.size() - 8;
    if (n > avail)
      throw IoError(pprl::detail::cat(src, ": truncated: header says ", n, " bytes of JSON, the file has ", avail,
                                " bytes after the length"));
    if (n < 2) throw IoError(pprl::detail::cat(src, ": header of ", n, " bytes is too short for a JSON object"));
    const std::string_view text(reinterpret_cast<const char*>(bytes.data() + 8), static_cast<std::size_t>(n));
    const Json header = parse_json(text, src);
    if (!header.is_object()) throw IoError(pprl::detail::cat(src, ": the header is not a JSON object"));
    const std::size_t data_start = 8 + static_cast<std::size_t>(n);
    const std::size_t data_size = bytes.size() - data_start;
    std::vector<std::pair<std::size_t, std::size_t>> ranges;
    for (const auto& [name, entry] : header.object()) {
      if (name == "__metadata__") {
        if (!entry.is_object()) throw IoError(pprl::detail::cat(src, ": __metadata__ is not an object"));
        for (const auto& [k, v] : entry.object()) {
          if (!v.is_string()) throw IoError(pprl::detail::cat(src, ": __metadata__[\"", k, "\"] is not a string"));
          st.metadata_[k] = v.string();
        }
        continue;
      }
      st.tensors_[name] = parse_entry(src, name, entry, data_size);
      ranges.emplace_back(st.tensors_[name].begin, st.tensors_[name].end);
    }
    std::sort(ranges.begin(), ranges.end());
    std::size_t pos = 0;
    for (const auto& [b, e] : ranges) {
      if (b != pos)
        throw IoError(pprl::detail::cat(src, ": tensor data ", b < pos ? "overlaps" : "has a gap", " at byte ", b,
                                  " of the data section"));
      pos = e;
    }
    if (pos != data_size)
      throw IoError(pprl::detail::cat(src, ": the data section has ", data_size, " bytes but the tensors cover ", pos));
    st.data_.assign(bytes.begin() + static_cast<std::ptrdiff_t>(data_start), bytes.end());
    return st;
  }

  /// Whether a tensor of this name exists.
  bool contains(const std::string& name) const { return tensors_.count(name) != 0; }
  /// The header entry of a tensor (IoError if absent).
  const TensorInfo& info(const std::string& name) const {
    const auto it = tensors_.find(name);
    if (it == tensors_.end()) throw IoError(pprl::detail::cat(source_, ": no tensor named '", name, "'"));
    return it->second;
  }
  /// Names of all tensors, sorted.
  std::vector<std::string> names() const {
    std::vector<std::string> out;
    for (const auto& kv : tensors_) out.push_back(kv.first);
    return out;
  }
  /// The metadata strings.
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  /// The file name used in messages.
  const std::string& source() const { return source_; }

  /// A tensor's values converted to T. Floating types convert among themselves, integers and bools among
  /// themselves; a float tensor read as an integer (or back) is an error.
  template <class T>
  std::vector<T> get(const std::string& name) const {
    const TensorInfo& t = info(name);
    std::vector<T> out(static_cast<std::size_t>(t.numel()));
    const std::uint8_t* p = data_.data() + t.begin;
    const bool want_float = std::is_floating_point_v<T>;
    const bool is_float = t.dtype == DType::F32 || t.dtype == DType::F64;
    if (want_float != is_float)
      throw IoError(pprl::detail::cat(source_, ": tensor '", name, "' has dtype ", dtype_name(t.dtype), ", cannot read it as ",
                                want_float ? "floating point" : "integer"));
    for (std::size_t i = 0; i < out.size(); ++i) out[i] = read_element<T>(t.dtype, p, i);
    return out;
  }

  /// Like get, but first checks the shape (ShapeError naming the tensor and both shapes).
  template <class T>
  std::vector<T> get(const std::string& name, const std::vector<std::int64_t>& expected_shape) const {
    const TensorInfo& t = info(name);
    if (t.shape != expected_shape)
      throw ShapeError(pprl::detail::cat(source_, ": tensor '", name, "' has shape ", shape_string(t.shape), ", expected ",
                                   shape_string(expected_shape)));
    return get<T>(name);
  }

 private:
  static TensorInfo parse_entry(const std::string& src, const std::string& name, const Json& e, std::size_t data_size) {
    auto bad = [&](const std::string& what) -> IoError {
      return IoError(pprl::detail::cat(src, ": tensor '", name, "': ", what));
    };
    if (!e.is_object()) throw bad("entry is not an object");
    const auto& o = e.object();
    for (const char* key : {"dtype", "shape", "data_offsets"})
      if (!o.count(key)) throw bad(std::string("missing \"") + key + "\"");
    if (o.size() != 3) throw bad("unexpected keys in the entry");
    TensorInfo t;
    if (!o.at("dtype").is_string()) throw bad("dtype is not a string");
    const std::string& dt = o.at("dtype").string();
    bool found = false;
    for (DType d : {DType::F64, DType::F32, DType::I64, DType::I32, DType::U8, DType::BOOL})
      if (dt == dtype_name(d)) {
        t.dtype = d;
        found = true;
      }
    if (!found) throw bad("unsupported dtype '" + dt + "'");
    if (!o.at("shape").is_array()) throw bad("shape is not an array");
    for (const auto& d : o.at("shape").array()) {
      if (!d.is_int() || d.integer() < 0) throw bad("shape entries must be non-negative integers");
      t.shape.push_back(d.integer());
    }
    const auto& off = o.at("data_offsets");
    if (!off.is_array() || off.array().size() != 2 || !off.array()[0].is_int() || !off.array()[1].is_int())
      throw bad("data_offsets must be two integers");
    const std::int64_t b = off.array()[0].integer(), en = off.array()[1].integer();
    if (b < 0 || en < b) throw bad(pprl::detail::cat("bad data_offsets [", b, ", ", en, "]"));
    if (static_cast<std::uint64_t>(en) > data_size)
      throw bad(pprl::detail::cat("truncated: data ends at byte ", en, " but the data section has ", data_size, " bytes"));
    t.begin = static_cast<std::size_t>(b);
    t.end = static_cast<std::size_t>(en);
    // The element count is formed step by step against what the data section can hold, so that a huge shape
    // is an error here rather than an overflow in numel().
    const std::uint64_t max_numel = static_cast<std::uint64_t>(data_size) / dtype_size(t.dtype);
    std::uint64_t numel = 1;
    bool zero = false;
    for (const auto d : t.shape) zero = zero || d == 0;
    if (!zero)
      for (const auto d : t.shape) {
        if (static_cast<std::uint64_t>(d) > max_numel / numel)
          throw bad(pprl::detail::cat("shape ", shape_string(t.shape), " of ", dt, " needs more than the ", data_size,
                                      " bytes of the data section"));
        numel *= static_cast<std::uint64_t>(d);
      }
    if (zero) numel = 0;
    if (static_cast<std::uint64_t>(en - b) != numel * dtype_size(t.dtype))
      throw bad(pprl::detail::cat("shape ", shape_string(t.shape), " of ", dt, " needs ", numel * dtype_size(t.dtype),
                                  " bytes, data_offsets give ", en - b));
    return t;
  }
  template <class T>
  static T read_element(DType d, const std::uint8_t* p, std::size_t i) {
    auto rd = [&](auto tag) {
      using U = decltype(tag);
      U v;
      std::memcpy(&v, p + i * sizeof(U), sizeof(U));
      return static_cast<T>(v);
    };
    switch (d) {
      case DType::F64: return rd(double{});
      case DType::F32: return rd(float{});
      case DType::I64: return rd(std::int64_t{});
      case DType::I32: return rd(std::int32_t{});
      case DType::U8: return rd(std::uint8_t{});
      case DType::BOOL: return static_cast<T>(p[i] != 0);
    }
    return T{};
  }

  std::string source_;
  std::map<std::string, TensorInfo> tensors_;
  std::map<std::string, std::string> metadata_;
  std::vector<std::uint8_t> data_;
};

/// A tensor to write: name, dtype, shape and a pointer to numel * dtype_size bytes.
struct TensorRef {
  std::string name;
  DType dtype;
  std::vector<std::int64_t> shape;
  const void* data;

  template <class T>
  static TensorRef of(std::string name, std::vector<std::int64_t> shape, const T* data) {
    return {std::move(name), dtype_of<T>(), std::move(shape), data};
  }
};

/// Serialises tensors (in the given order) and metadata into safetensors bytes.
inline std::vector<std::uint8_t> serialize_safetensors(const std::vector<TensorRef>& tensors,
                                                       const std::map<std::string, std::string>& metadata = {}) {
  std::string header = "{";
  bool first = true;
  if (!metadata.empty()) {
    header += "\"__metadata__\":{";
    bool f2 = true;
    for (const auto& [k, v] : metadata) {
      if (!f2) header += ',';
      header += json_quote(k);
      header += ':';
      header += json_quote(v);
      f2 = false;
    }
    header += "}";
    first = false;
  }
  std::size_t offset = 0;
  std::map<std::string, int> seen;
  for (const auto& t : tensors) {
    require(t.name != "__metadata__" && !seen.count(t.name), "safetensors: duplicate or reserved tensor name '",
            t.name, "'");
    seen[t.name] = 1;
    std::int64_t numel = 1;
    for (auto d : t.shape) {
      require(d >= 0, "safetensors: tensor '", t.name, "' has a negative dimension");
      numel *= d;
    }
    const std::size_t bytes = static_cast<std::size_t>(numel) * dtype_size(t.dtype);
    if (!first) header += ',';
    header += json_quote(t.name);
    header += ":{\"dtype\":\"";
    header += dtype_name(t.dtype);
    header += "\",\"shape\":[";
    for (std::size_t i = 0; i < t.shape.size(); ++i) {
      if (i) header += ',';
      header += std::to_string(t.shape[i]);
    }
    header += "],\"data_offsets\":[";
    header += std::to_string(offset);
    header += ',';
    header += std::to_string(offset + bytes);
    header += "]}";
    offset += bytes;
    first = false;
  }
  header += "}";
  while ((8 + header.size()) % 8 != 0) header += ' ';
  std::vector<std::uint8_t> out(8 + header.size() + offset);
  const std::uint64_t n = header.size();
  std::memcpy(out.data(), &n, 8);
  std::memcpy(out.data() + 8, header.data(), header.size());
  std::size_t pos = 8 + header.size();
  for (const auto& t : tensors) {
    std::int64_t numel = 1;
    for (auto d : t.shape) numel *= d;
    const std::size_t bytes = static_cast<std::size_t>(numel) * dtype_size(t.dtype);
    if (bytes) std::memcpy(out.data() + pos, t.data, bytes);
    pos += bytes;
  }
  return out;
}

/// Writes bytes to path atomically: a temporary file in the same folder, flushed, then renamed over path.
inline void write_file_atomic(const std::filesystem::path& path, const std::vector<std::uint8_t>& bytes) {
  std::filesystem::path tmp = path;
  tmp += ".tmp";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) throw IoError(pprl::detail::cat("cannot write '", tmp.string(), "'"));
    out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
    out.flush();
    if (!out) {
      out.close();
      std::error_code ec;
      std::filesystem::remove(tmp, ec);
      throw IoError(pprl::detail::cat("writing '", tmp.string(), "' failed; '", path.string(), "' is unchanged"));
    }
  }
  // flush the data to the disk before the rename makes it the checkpoint (a power loss then leaves the old
  // file or the new one, never a renamed file with missing blocks)
  if (const int fd = ::open(tmp.c_str(), O_RDONLY); fd >= 0) {
    ::fsync(fd);
    ::close(fd);
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);
  if (ec) {
    std::filesystem::remove(tmp, ec);
    throw IoError(pprl::detail::cat("cannot rename '", tmp.string(), "' to '", path.string(), "'"));
  }
}

/// Saves tensors and metadata as a safetensors file (atomically).
inline void save_safetensors(const std::filesystem::path& path, const std::vector<TensorRef>& tensors,
                             const std::map<std::string, std::string>& metadata = {}) {
  write_file_atomic(path, serialize_safetensors(tensors, metadata));
}

}  // namespace pprl::io
