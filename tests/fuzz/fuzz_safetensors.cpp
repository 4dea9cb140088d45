// libFuzzer target: arbitrary bytes as a safetensors file. The reader must either accept the bytes (then every
// tensor is read, in every element type its dtype allows, and the file is offered to load_state_dict of a small
// module) or throw a pprl::Error. A crash, a sanitizer report or any other exception is a bug in pprl.
// Built and run by scripts/fuzz.sh; seeds in tests/fuzz/corpus/fuzz_safetensors/.
#include <cstddef>
#include <cstdint>
#include <vector>

#include "pprl/io/safetensors.hpp"
#include "pprl/io/state_dict.hpp"
#include "pprl/nn/mlp.hpp"

namespace {
using Small = pprl::nn::Mlp<float, pprl::nn::WithBatchNorm, pprl::nn::ReLU, 4, 8, 3>;

void read_all(const pprl::io::SafeTensors& st) {
  for (const auto& name : st.names()) {
    const auto& info = st.info(name);
    const bool is_float = info.dtype == pprl::io::DType::F32 || info.dtype == pprl::io::DType::F64;
    if (is_float) {
      const auto f = st.get<float>(name);
      const auto d = st.get<double>(name, info.shape);
      if (f.size() != d.size() || static_cast<std::int64_t>(f.size()) != info.numel()) __builtin_trap();
    } else {
      const auto i = st.get<std::int64_t>(name);
      const auto u = st.get<std::uint8_t>(name);
      const auto b = st.get<bool>(name);
      if (i.size() != u.size() || i.size() != b.size()) __builtin_trap();
    }
    // the wrong kind is a pprl::Error, never a crash
    try {
      if (is_float) (void)st.get<std::int32_t>(name);
      else (void)st.get<float>(name);
      __builtin_trap();  // must not succeed
    } catch (const pprl::Error&) {
    }
  }
  (void)st.metadata();
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::vector<std::uint8_t> bytes(data, data + size);
  try {
    const auto st = pprl::io::SafeTensors::parse(std::move(bytes), "fuzz");
    read_all(st);
    static Small module;  // one module for every input: a failed load must leave it usable
    for (const bool strict : {true, false}) {
      try {
        pprl::io::load_state_dict(module, st, strict);
      } catch (const pprl::Error&) {
      }
    }
    pprl::io::NameMap map;
    map.prefix("net.", "").skip("extra.");
    try {
      pprl::io::load_state_dict(module, st, map);
    } catch (const pprl::Error&) {
    }
  } catch (const pprl::Error&) {
    // a clear error is the expected outcome for most inputs
  }
  return 0;
}
