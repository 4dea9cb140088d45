// libFuzzer target: arbitrary bytes as a ragged cloud batch, checked by validate_structure, the CloudBatch
// constructor (buffer + offsets) and validate. Any pprl::Error is fine; a crash, a sanitizer report or any other
// exception is a bug in pprl. Built and run by scripts/fuzz.sh; seeds in tests/fuzz/corpus/fuzz_cloud_batch/.
//
// Input layout:
//   byte 0      flags: bit 0 width (0: xyz, 1: xyz+rgb), bit 1 allow_empty, bit 2 wide offsets
//   byte 1      number of offset entries E = byte % 40 (B = E - 1 clouds; E = 0 gives no offsets at all)
//   offsets     wide: E little-endian int64 values as they are; narrow: E int8 values, the first one as it is,
//               each next one a delta added to the previous (negative deltas give non-monotone offsets)
//   rest        float32 scalars (a trailing partial float is dropped), not necessarily a multiple of the width
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <span>
#include <vector>

#include "pprl/cloud/batch.hpp"

namespace {
template <int Width>
void check(const std::vector<float>& values, const std::vector<pprl::Index>& offsets, bool allow_empty) {
  // structure only: reads nothing but the offsets
  try {
    pprl::CloudBatchView<Width> view{values.data(), std::span<const pprl::Index>(offsets)};
    pprl::validate_structure(view, allow_empty);
  } catch (const pprl::Error&) {
  }
  // the owning batch checks that buffer and offsets agree, so validating it afterwards is safe
  try {
    pprl::CloudBatch<Width> batch(values, offsets);
    if (batch.total_points() * Width != static_cast<pprl::Index>(batch.values().size())) __builtin_trap();
    pprl::Index sum = 0;
    for (pprl::Index b = 0; b < batch.size(); ++b) sum += batch.cloud_size(b);
    if (sum != batch.total_points()) __builtin_trap();
    (void)batch.view().max_cloud_size();
    try {
      pprl::validate(batch.view(), allow_empty);
    } catch (const pprl::Error&) {
    }
    try {
      batch.validate();
    } catch (const pprl::Error&) {
    }
    // appending the batch's clouds to a fresh one gives the same batch
    pprl::CloudBatch<Width> copy;
    for (pprl::Index b = 0; b < batch.size(); ++b) copy.push_back(batch.cloud(b));
    if (copy.offsets() != batch.offsets() || copy.values().size() != batch.values().size()) __builtin_trap();
  } catch (const pprl::Error&) {
  }
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 2) return 0;
  const std::uint8_t flags = data[0];
  const std::size_t entries = data[1] % 40;
  const bool wide = flags & 4;
  std::size_t pos = 2;
  std::vector<pprl::Index> offsets;
  for (std::size_t e = 0; e < entries; ++e) {
    if (wide) {
      if (pos + 8 > size) return 0;
      std::int64_t v;
      std::memcpy(&v, data + pos, 8);
      pos += 8;
      offsets.push_back(v);
    } else {
      if (pos + 1 > size) return 0;
      const auto v = static_cast<std::int8_t>(data[pos++]);
      offsets.push_back(offsets.empty() ? v : offsets.back() + v);
    }
  }
  std::vector<float> values((size - pos) / 4);
  if (!values.empty()) std::memcpy(values.data(), data + pos, values.size() * 4);
  if (flags & 1) check<6>(values, offsets, flags & 2);
  else check<3>(values, offsets, flags & 2);
  return 0;
}
