#pragma once
// Max-pooling over groups of rows (the PointNet patch max, argmax kept for backward) and sequence pooling
// (CCT's attention pooling as PointPatchRL uses it: LN, Linear(D -> 1), softmax over tokens, weighted sum of
// the normalised tokens), optionally excluding padding tokens from the softmax.
#include <limits>
#include <string>

#include "pprl/nn/linear.hpp"
#include "pprl/nn/norm.hpp"

namespace pprl::nn {

/// y[g] = max over rows g*S .. g*S+S-1 of x, per column; the first maximal row wins ties.
template <class T>
struct MaxPoolGroups {
  /// The winning row (within the group) per output element.
  struct Cache {
    Workspace<std::int32_t> argmax;
    Eigen::Index groups = 0, group_size = 0, cols = 0;
  };
  /// x: [groups*group_size, C] -> y: [groups, C].
  static void forward(In<T> x, Out<T> y, Eigen::Index group_size, Cache* cache = nullptr) {
    require(group_size > 0 && x.rows() % group_size == 0, "MaxPoolGroups: ", x.rows(),
            " rows are not a whole number of groups of ", group_size);
    const Eigen::Index G = x.rows() / group_size, C = x.cols();
    check_shape(y, G, C, "MaxPoolGroups::forward output");
    std::int32_t* am = cache ? cache->argmax.data(static_cast<std::size_t>(G * C)) : nullptr;
    if (cache) {
      cache->groups = G;
      cache->group_size = group_size;
      cache->cols = C;
    }
    for_row_chunks(G, group_size * C, [&](Eigen::Index g0, Eigen::Index g1) {
      for (Eigen::Index g = g0; g < g1; ++g) {
        T* yr = y.data() + g * y.outerStride();
        const T* x0 = x.data() + g * group_size * x.outerStride();
        for (Eigen::Index c = 0; c < C; ++c) yr[c] = x0[c];
        if (!am) {
          for (Eigen::Index s = 1; s < group_size; ++s) {
            const T* xr = x.data() + (g * group_size + s) * x.outerStride();
            for (Eigen::Index c = 0; c < C; ++c) yr[c] = xr[c] > yr[c] ? xr[c] : yr[c];
          }
          continue;
        }
        std::int32_t* ar = am + g * C;
        for (Eigen::Index c = 0; c < C; ++c) ar[c] = 0;
        for (Eigen::Index s = 1; s < group_size; ++s) {
          const T* xr = x.data() + (g * group_size + s) * x.outerStride();
          const auto si = static_cast<std::int32_t>(s);
          for (Eigen::Index c = 0; c < C; ++c) {  // branch-free, so that it vectorises
            const bool gt = xr[c] > yr[c];
            yr[c] = gt ? xr[c] : yr[c];
            ar[c] = gt ? si : ar[c];
          }
        }
      }
    });
  }
  /// dx = scatter of dy to the winning rows (dx is overwritten).
  static void backward(In<T> dy, const Cache& c, Out<T> dx) {
    check_shape(dy, c.groups, c.cols, "MaxPoolGroups::backward output gradient");
    check_shape(dx, c.groups * c.group_size, c.cols, "MaxPoolGroups::backward input gradient");
    const std::int32_t* am = c.argmax.data();
    for_row_chunks(c.groups, c.group_size * c.cols, [&](Eigen::Index g0, Eigen::Index g1) {
      dx.middleRows(g0 * c.group_size, (g1 - g0) * c.group_size).setZero();
      for (Eigen::Index g = g0; g < g1; ++g)
        for (Eigen::Index col = 0; col < c.cols; ++col) dx(g * c.group_size + am[g * c.cols + col], col) = dy(g, col);
    });
  }

};

/// Sequence pooling of D-wide tokens: z = LN(x); a = softmax_t(z w + b); e = sum_t a_t z_t.
template <int D, class T = float>
struct SequencePooling {
  static constexpr int width = D;
  LayerNorm<D, T> norm;
  Linear<D, 1, T> attention;

  /// Normalised tokens and weights for backward.
  struct Cache {
    typename LayerNorm<D, T>::Cache ln;
    Workspace<T> z, a;
    Eigen::Index batch = 0, length = 0;
  };

  SequencePooling() = default;
  explicit SequencePooling(Rng& rng, Init init = Init::trunc_normal) { attention.reset(rng, init); }

  /// x: [batch*length, D] -> e: [batch, D]. With key_padding (true = padding, [batch, length]) the padding
  /// tokens get weight 0 (every sample needs one real token); without it every token takes part, as in the
  /// reference.
  void forward(In<T> x, Out<T> e, Eigen::Index batch, Eigen::Index length, const bool* key_padding = nullptr,
               Cache* cache_in = nullptr) {
    const Eigen::Index N = batch * length;
    check_shape(x, N, D, "SequencePooling::forward input");
    check_shape(e, batch, D, "SequencePooling::forward output");
    Cache& c = cache_in ? *cache_in : scratch_;
    c.batch = batch;
    c.length = length;
    MatMap<T> z = c.z.view(N, D), a = c.a.view(N, 1);
    norm.forward(x, z, &c.ln);
    attention.forward(z, a);
    for (Eigen::Index b = 0; b < batch; ++b) {
      T mx = -std::numeric_limits<T>::infinity();
      for (Eigen::Index t = 0; t < length; ++t) {
        if (key_padding && key_padding[b * length + t]) continue;
        mx = std::max(mx, a(b * length + t, 0));
      }
      require(mx > -std::numeric_limits<T>::infinity(), "SequencePooling: sample ", b, " has only padding tokens");
      T sum = 0;
      for (Eigen::Index t = 0; t < length; ++t) {
        T& v = a(b * length + t, 0);
        v = (key_padding && key_padding[b * length + t]) ? T(0) : std::exp(v - mx);
        sum += v;
      }
      e.row(b).setZero();
      for (Eigen::Index t = 0; t < length; ++t) {
        a(b * length + t, 0) /= sum;
        e.row(b) += a(b * length + t, 0) * z.row(b * length + t);
      }
    }
  }

  /// Accumulates the parameter gradients, writes dx when given; x is the forward input.
  void backward(In<T> x, In<T> de, Cache& c, Out<T>* dx = nullptr) {
    const Eigen::Index N = c.batch * c.length, L = c.length;
    check_shape(de, c.batch, D, "SequencePooling::backward output gradient");
    const MatMap<T> z = c.z.view(N, D), a = c.a.view(N, 1);
    MatMap<T> dz = w_dz_.view(N, D), ds = w_ds_.view(N, 1);
    for (Eigen::Index b = 0; b < c.batch; ++b) {
      T dot = 0;
      for (Eigen::Index t = 0; t < L; ++t) {
        const Eigen::Index r = b * L + t;
        ds(r, 0) = de.row(b).dot(z.row(r));  // d e / d a_t
        dot += a(r, 0) * ds(r, 0);
      }
      for (Eigen::Index t = 0; t < L; ++t) {
        const Eigen::Index r = b * L + t;
        ds(r, 0) = a(r, 0) * (ds(r, 0) - dot);  // softmax backward (0 at padding, where a = 0)
        dz.row(r) = a(r, 0) * de.row(b);
      }
    }
    Out<T> dz_extra(w_dz2_.view(N, D));
    attention.backward(z, ds, &dz_extra);
    dz += dz_extra;
    norm.backward(x, dz, c.ln, dx);
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    norm.for_each_param(f, prefix + "norm.");
    attention.for_each_param(f, prefix + "attention.");
  }
  template <class F>
  void for_each_buffer(F&&, const std::string& = "") {}

 private:
  Cache scratch_;
  Workspace<T> w_dz_, w_ds_, w_dz2_;
};

}  // namespace pprl::nn
