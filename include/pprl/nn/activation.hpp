#pragma once
// Element-wise activations as policies (ReLU, GELU with the exact erf, ELU, tanh, identity), vectorised with
// xsimd over contiguous buffers, and dropout with a seeded generator.
#include <xsimd/xsimd.hpp>

#include <cmath>
#include <numbers>

#include "pprl/core/parallel.hpp"
#include "pprl/core/random.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// max(x, 0); the gradient is 0 at x = 0 (as PyTorch).
struct ReLU {
  static constexpr const char* name = "relu";
  static constexpr bool needs_output = false;  ///< df uses y = f(x)
  template <class V>
  static V f(const V& x) {
    return xsimd::max(x, V(0));
  }
  template <class V>
  static V df(const V& x, const V&) {
    return xsimd::select(x > V(0), V(1), V(0));
  }
};

/// x * Phi(x) with the exact erf (torch.nn.GELU's default).
struct GELU {
  static constexpr const char* name = "gelu";
  static constexpr bool needs_output = false;  ///< df uses y = f(x)
  template <class V>
  static V f(const V& x) {
    using T = typename V::value_type;
    return T(0.5) * x * (V(1) + xsimd::erf(x * V(T(std::numbers::sqrt2 / 2))));
  }
  template <class V>
  static V df(const V& x, const V&) {
    using T = typename V::value_type;
    const V cdf = T(0.5) * (V(1) + xsimd::erf(x * V(T(std::numbers::sqrt2 / 2))));
    const V pdf = V(T(0.5 * std::numbers::inv_sqrtpi * std::numbers::sqrt2)) * xsimd::exp(T(-0.5) * x * x);
    return cdf + x * pdf;
  }
};

/// x for x > 0, exp(x) - 1 otherwise (alpha 1, torch.nn.ELU's default).
struct ELU {
  static constexpr const char* name = "elu";
  static constexpr bool needs_output = true;  ///< df uses y = f(x)
  template <class V>
  static V f(const V& x) {
    return xsimd::select(x > V(0), x, xsimd::expm1(xsimd::min(x, V(0))));
  }
  template <class V>
  static V df(const V& x, const V& y) {
    return xsimd::select(x > V(0), V(1), y + V(1));
  }
};

/// tanh(x).
struct Tanh {
  static constexpr const char* name = "tanh";
  static constexpr bool needs_output = true;  ///< df uses y = f(x)
  template <class V>
  static V f(const V& x) {
    return xsimd::tanh(x);
  }
  template <class V>
  static V df(const V&, const V& y) {
    return V(1) - y * y;
  }
};

/// The identity (a plain layer).
struct Identity {
  static constexpr const char* name = "identity";
  static constexpr bool needs_output = false;  ///< df uses y = f(x)
  template <class V>
  static V f(const V& x) {
    return x;
  }
  template <class V>
  static V df(const V&, const V&) {
    return V(1);
  }
};

namespace detail {
template <class T>
using Batch = xsimd::batch<T>;
}  // namespace detail

namespace detail {
template <class Act, class T>
void activation_forward_serial(const T* x, T* y, std::size_t n) {
  using B = Batch<T>;
  constexpr std::size_t L = B::size;
  std::size_t i = 0;
  for (; i + L <= n; i += L) Act::f(B::load_unaligned(x + i)).store_unaligned(y + i);
  if (i < n) {  // the tail through one padded batch, so every element uses the same SIMD formula
    alignas(64) T buf[L] = {};
    for (std::size_t j = i; j < n; ++j) buf[j - i] = x[j];
    Act::f(B::load_aligned(buf)).store_aligned(buf);
    for (std::size_t j = i; j < n; ++j) y[j] = buf[j - i];
  }
}

template <class Act, class T>
void activation_backward_serial(const T* x, const T* y, const T* dy, T* dx, std::size_t n) {
  using B = Batch<T>;
  constexpr std::size_t L = B::size;
  std::size_t i = 0;
  for (; i + L <= n; i += L)
    (B::load_unaligned(dy + i) * Act::df(B::load_unaligned(x + i), B::load_unaligned(y + i))).store_unaligned(dx + i);
  if (i < n) {
    alignas(64) T bx[L] = {}, by[L] = {}, bd[L] = {};
    for (std::size_t j = i; j < n; ++j) {
      bx[j - i] = x[j];
      by[j - i] = y[j];
      bd[j - i] = dy[j];
    }
    (B::load_aligned(bd) * Act::df(B::load_aligned(bx), B::load_aligned(by))).store_aligned(bd);
    for (std::size_t j = i; j < n; ++j) dx[j] = bd[j - i];
  }
}

}  // namespace detail

/// y = Act(x) over n contiguous values (y may alias x). Large buffers are cut among the threads at multiples of
/// the SIMD width, so every value goes through the same formula whatever the thread count.
template <class Act, class T>
void activation_forward(const T* x, T* y, std::size_t n) {
  parallel_chunks(static_cast<std::int64_t>(n), kMinValuesPerThread, detail::Batch<T>::size,
                  [&](std::int64_t b, std::int64_t e) {
                    detail::activation_forward_serial<Act>(x + b, y + b, static_cast<std::size_t>(e - b));
                  });
}

/// dx = dy * Act'(x) (y = Act(x) is passed for the activations whose derivative uses it); dx may alias dy.
template <class Act, class T>
void activation_backward(const T* x, const T* y, const T* dy, T* dx, std::size_t n) {
  parallel_chunks(static_cast<std::int64_t>(n), kMinValuesPerThread, detail::Batch<T>::size,
                  [&](std::int64_t b, std::int64_t e) {
                    detail::activation_backward_serial<Act>(x + b, y + b, dy + b, dx + b, static_cast<std::size_t>(e - b));
                  });
}

/// Matrix forms of the two functions above (contiguous row-major matrices).
template <class Act, class T>
void activation_forward(In<T> x, Out<T> y) {
  check_shape(y, x.rows(), x.cols(), "activation output");
  activation_forward<Act>(x.data(), y.data(), static_cast<std::size_t>(x.size()));
}
template <class Act, class T>
void activation_backward(In<T> x, In<T> y, In<T> dy, Out<T> dx) {
  activation_backward<Act>(x.data(), y.data(), dy.data(), dx.data(), static_cast<std::size_t>(x.size()));
}

/// Inverted dropout with probability p: in training, zeroes each value with probability p and scales the
/// rest by 1/(1-p), drawing from its own seeded generator; the identity in evaluation or when p = 0.
template <class T = float>
struct Dropout {
  double p = 0.0;
  Rng rng{0};

  /// The scale factors used (0 or 1/(1-p)) per element, for backward.
  struct Cache {
    Workspace<T> mask;
    std::size_t n = 0;
    bool active = false;
  };

  explicit Dropout(double prob = 0.0, std::uint64_t seed = 0) : p(prob), rng(seed) {
    require(prob >= 0.0 && prob < 1.0, "Dropout: probability must be in [0, 1), got ", prob);
  }

  /// y = dropout(x) in place or not (y may alias x).
  void forward(T* x, T* y, std::size_t n, Mode mode, Cache* cache = nullptr) {
    const bool active = mode == Mode::train && p > 0.0;
    if (cache) {
      cache->active = active;
      cache->n = n;
    }
    if (!active) {
      if (x != y) std::copy(x, x + n, y);
      return;
    }
    T* m = cache ? cache->mask.data(n) : nullptr;
    const T scale = static_cast<T>(1.0 / (1.0 - p));
    // One draw from the layer's generator per call; run r of kRun values then draws from its own generator,
    // seeded from that draw and r (as the attention's dropout does per head), so the runs can be cut among the
    // threads and the mask is the same whichever thread draws a run.
    const std::uint64_t seed = rng();
    const std::int64_t total = static_cast<std::int64_t>(n);
    parallel_chunks(total, kMinValuesPerThread, kRun, [&](std::int64_t b, std::int64_t e) {
      for (std::int64_t r0 = b; r0 < e; r0 += kRun) {
        Rng local(seed + 0x9E3779B97F4A7C15ull * static_cast<std::uint64_t>(r0 / kRun + 1));
        const std::int64_t r1 = std::min(e, r0 + kRun);
        for (std::int64_t i = r0; i < r1; ++i) {
          const T s = local.uniform() < p ? T(0) : scale;
          if (m) m[i] = s;
          y[i] = x[i] * s;
        }
      }
    });
  }
  /// dx = dy * mask (dx may alias dy).
  void backward(const T* dy, T* dx, std::size_t n, const Cache& cache) const {
    if (!cache.active) {
      if (dx != dy) std::copy(dy, dy + n, dx);
      return;
    }
    const T* m = cache.mask.data();
    parallel_chunks(static_cast<std::int64_t>(n), kMinValuesPerThread, 16, [&](std::int64_t b, std::int64_t e) {
      for (std::int64_t i = b; i < e; ++i) dx[i] = dy[i] * m[i];
    });
  }

 private:
  static constexpr std::int64_t kRun = 4096;  // values per generator
};

}  // namespace pprl::nn
