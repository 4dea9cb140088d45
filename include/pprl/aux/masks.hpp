#pragma once
// The attention masks of the PPRL+Aux masked autoregressive reconstruction (docs/reference.md section 5.2): a
// causal mask, plus per sample a random 70 % of the real tokens after the first floor(0.15 N), which are never
// masked; a masked token is hidden as a key from every other query but still sees itself; padding is excluded from
// the counts and hidden by the key-padding mask. The same masks serve the encoder and the decoder.
#include <algorithm>
#include <memory>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/random.hpp"
#include "pprl/nn/attention.hpp"

namespace pprl::aux {

/// The masking ratios (the reference's mask_ratio 0.7, keep_first_tokens_ratio 0.15).
struct MaskOptions {
  float mask_ratio = 0.7f;
  float keep_first_ratio = 0.15f;
};

/// For a sample of n real tokens: the number of leading positions never masked, K = int(float32(n * 0.15)), and
/// the number masked among the rest, M = int(float32((n - K) * 0.7)), in float32 as the reference computes them.
struct MaskCounts {
  Index keep = 0, masked = 0;
};
inline MaskCounts mask_counts(Index n, const MaskOptions& o = {}) {
  const auto keep = static_cast<Index>(static_cast<float>(n) * o.keep_first_ratio);
  const auto masked = static_cast<Index>(static_cast<float>(n - keep) * o.mask_ratio);
  return {keep, masked};
}

/// Key-padding, random and combined masks for `batch` samples padded to `length` tokens (true = hidden).
class GptMasks {
 public:
  /// Draws every sample's random mask: the reference's row [K x false] + shuffle([M x true] +
  /// [(n-K-M) x false]) + [(M_max - M) x true] + [false ...], the tail lying on padding.
  void build(const std::vector<Index>& counts, Index length, Rng& rng, const MaskOptions& o = {}) {
    check(o);
    setup(counts, length);
    Index m_max = 0;
    for (Index n : counts) m_max = std::max(m_max, mask_counts(n, o).masked);
    for (Index b = 0; b < batch_; ++b) {
      const Index n = counts[b];
      const auto [k, m] = mask_counts(n, o);
      bool* row = random_.get() + b * length_;
      std::fill(row, row + length_, false);
      std::fill(row + k, row + k + m, true);
      rng.shuffle(row + k, row + n);
      std::fill(row + n, row + std::min(length_, n + (m_max - m)), true);
    }
    combine();
  }

  /// Uses the given random key masks [batch, length] (true = masked), e.g. to reproduce a recorded run. Each
  /// sample must mask exactly M of its real tokens and none of the first K.
  void build_from(const std::vector<Index>& counts, Index length, const bool* random, const MaskOptions& o = {}) {
    check(o);
    setup(counts, length);
    for (Index b = 0; b < batch_; ++b) {
      const Index n = counts[b];
      const auto [k, m] = mask_counts(n, o);
      const bool* src = random + b * length_;
      Index masked = 0;
      for (Index t = 0; t < n; ++t) {
        if (src[t] && t < k)
          throw InvalidArgument(pprl::detail::cat("GptMasks: the random mask of sample ", b, " hides position ", t,
                                                  ", one of its first ", k, " tokens, which are always kept"));
        masked += src[t] ? 1 : 0;
      }
      if (masked != m)
        throw InvalidArgument(pprl::detail::cat("GptMasks: the random mask of sample ", b, " hides ", masked,
                                                " of its ", n, " real tokens; the masking ratio asks for ", m));
      std::copy(src, src + length_, random_.get() + b * length_);
    }
    combine();
  }

  /// The masks as the attention layers take them.
  nn::AttentionMask view() const { return {key_padding_.get(), attn_.get()}; }
  const bool* key_padding() const { return key_padding_.get(); }  ///< [batch, length]
  const bool* random() const { return random_.get(); }            ///< [batch, length]
  const bool* attn() const { return attn_.get(); }                ///< [batch, length, length]
  Index batch() const { return batch_; }
  Index length() const { return length_; }

 private:
  static void check(const MaskOptions& o) {
    require(o.mask_ratio >= 0.0f && o.mask_ratio < 1.0f, "GptMasks: mask_ratio must be in [0, 1), got ", o.mask_ratio);
    require(o.keep_first_ratio >= 0.0f && o.keep_first_ratio < 1.0f,
            "GptMasks: keep_first_ratio must be in [0, 1), got ", o.keep_first_ratio);
  }
  void setup(const std::vector<Index>& counts, Index length) {
    require(length > 0, "GptMasks: the sequence length must be positive");
    batch_ = static_cast<Index>(counts.size());
    length_ = length;
    for (Index b = 0; b < batch_; ++b)
      require(counts[b] >= 1 && counts[b] <= length, "GptMasks: sample ", b, " has ", counts[b],
              " real tokens, outside [1, ", length, "]");
    grow(key_padding_, kp_cap_, batch_ * length_);
    grow(random_, random_cap_, batch_ * length_);
    grow(attn_, attn_cap_, batch_ * length_ * length_);
    for (Index b = 0; b < batch_; ++b)
      for (Index t = 0; t < length_; ++t) key_padding_[b * length_ + t] = t >= counts[b];
  }
  // attn[b, i, j] = j > i (causal) or (key j randomly masked and j != i)
  void combine() {
    for (Index b = 0; b < batch_; ++b) {
      const bool* r = random_.get() + b * length_;
      for (Index i = 0; i < length_; ++i) {
        bool* row = attn_.get() + (b * length_ + i) * length_;
        for (Index j = 0; j < length_; ++j) row[j] = j > i || (r[j] && j != i);
      }
    }
  }
  static void grow(std::unique_ptr<bool[]>& p, Index& cap, Index n) {
    if (n > cap) {
      p.reset(new bool[static_cast<std::size_t>(n)]);
      cap = n;
    }
  }
  std::unique_ptr<bool[]> key_padding_, random_, attn_;
  Index kp_cap_ = 0, random_cap_ = 0, attn_cap_ = 0, batch_ = 0, length_ = 0;
};

}  // namespace pprl::aux
