#pragma once
// A multi-layer perceptron from a compile-time list of widths, as PyG's MLP builds it: Linear, then (for every
// layer but the last) an optional norm and the activation; the last layer is plain. The layers live in a
// Boost.Hana tuple so that their widths, and the parameter names lins.i / norms.i, are known at compile time.
#include <boost/hana.hpp>

#include <string>
#include <type_traits>

#include "pprl/nn/activation.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/norm.hpp"

namespace pprl::nn {

/// No normalisation between layers.
struct NoNorm {
  template <int C, class T>
  struct layer {
    struct Cache {};
    void forward(In<T> x, Out<T> y, Mode, Cache*) { y = x; }
    void backward(In<T>, In<T> dy, const Cache&, Out<T>* dx) {
      if (dx) *dx = dy;
    }
    template <class F>
    void for_each_param(F&&, const std::string& = "") {}
    template <class F>
    void for_each_buffer(F&&, const std::string& = "") {}
  };
};
/// BatchNorm over rows between layers (PyG's norm="batch_norm").
struct WithBatchNorm {
  template <int C, class T>
  struct layer : BatchNorm<C, T> {
    using Cache = typename BatchNorm<C, T>::Cache;
    void forward(In<T> x, Out<T> y, Mode mode, Cache* c) { BatchNorm<C, T>::forward(x, y, mode, c); }
  };
};
/// Per-row LayerNorm between layers.
struct WithLayerNorm {
  template <int C, class T>
  struct layer : LayerNorm<C, T> {
    using Cache = typename LayerNorm<C, T>::Cache;
    void forward(In<T> x, Out<T> y, Mode, Cache* c) { LayerNorm<C, T>::forward(x, y, c); }
  };
};

/// MLP with widths W0 -> W1 -> ... -> Wn, Norm and Act between layers, plain last layer.
template <class T, class Norm, class Act, int... Widths>
struct Mlp {
  static_assert(sizeof...(Widths) >= 2, "Mlp: give at least an input and an output width");
  static constexpr auto widths = boost::hana::make_tuple(boost::hana::int_c<Widths>...);
  static constexpr int depth = sizeof...(Widths) - 1;
  static constexpr int in_features = boost::hana::at_c<0>(widths);
  static constexpr int out_features = boost::hana::back(widths);
  using scalar_type = T;
  static constexpr bool kPlain = std::is_same_v<Norm, NoNorm>;  // no norm layers: Act directly on each Linear's output
  static constexpr bool kInPlace = kPlain && std::is_same_v<Act, ReLU>;  // and z_i not kept: a_{i+1} > 0 iff z_i > 0

  template <int I>
  using LinearAt = Linear<boost::hana::at_c<I>(widths).value, boost::hana::at_c<I + 1>(widths).value, T>;
  template <int I>
  using NormAt = typename Norm::template layer<boost::hana::at_c<I + 1>(widths).value, T>;

  static constexpr auto layer_indices = boost::hana::make_range(boost::hana::int_c<0>, boost::hana::int_c<depth>);
  static constexpr auto hidden_indices =
      boost::hana::make_range(boost::hana::int_c<0>, boost::hana::int_c<depth - 1>);

  template <class Idx>
  struct LinearTuple;
  template <std::size_t... I>
  struct LinearTuple<std::index_sequence<I...>> {
    using type = boost::hana::tuple<LinearAt<static_cast<int>(I)>...>;
  };
  template <class Idx>
  struct NormTuple;
  template <std::size_t... I>
  struct NormTuple<std::index_sequence<I...>> {
    using type = boost::hana::tuple<NormAt<static_cast<int>(I)>...>;
    using cache = boost::hana::tuple<typename NormAt<static_cast<int>(I)>::Cache...>;
  };
  using Linears = typename LinearTuple<std::make_index_sequence<depth>>::type;
  using Norms = typename NormTuple<std::make_index_sequence<depth - 1>>::type;

  Linears lins;
  Norms norms;

  /// Per-layer activations: z_i = lins[i](a_i), n_i = norms[i](z_i), a_{i+1} = Act(n_i); the input a_0 is the
  /// caller's. Without norm layers (NoNorm) n_i is z_i and is not stored, and with ReLU neither is z_i (the
  /// activation runs in place: ReLU's derivative, 1 where its input is positive, reads the same from its output).
  struct Cache {
    typename NormTuple<std::make_index_sequence<depth - 1>>::cache norm_caches;
    Workspace<T> z[depth], n[depth], a[depth];
    Eigen::Index rows = 0;
  };

  Mlp() = default;
  explicit Mlp(Rng& rng, Init init = Init::torch_default) { reset(rng, init); }
  void reset(Rng& rng, Init init = Init::torch_default) {
    boost::hana::for_each(lins, [&](auto& l) { l.reset(rng, init); });
  }

  /// y = MLP(x); x: [rows, W0], y: [rows, Wn].
  void forward(In<T> x, Out<T> y, Mode mode, Cache* cache_in = nullptr) {
    check_cols(x, in_features, "Mlp::forward input");
    check_shape(y, x.rows(), out_features, "Mlp::forward output");
    Cache& c = cache_in ? *cache_in : scratch_;
    const Eigen::Index R = x.rows();
    c.rows = R;
    boost::hana::for_each(layer_indices, [&](auto i) {
      constexpr int I = decltype(i)::value;
      constexpr int w_out = boost::hana::at_c<I + 1>(widths).value;
      constexpr int w_in = boost::hana::at_c<I>(widths).value;
      const auto input = I == 0 ? CMatMap<T>(x.data(), R, w_in) : CMatMap<T>(c.a[I > 0 ? I - 1 : 0].data(), R, w_in);
      if constexpr (I == depth - 1) {
        boost::hana::at_c<I>(lins).forward(input, y);
      } else {
        MatMap<T> a = c.a[I].view(R, w_out);
        if constexpr (kInPlace) {  // ReLU without norm: the Linear writes a, the activation runs in place
          boost::hana::at_c<I>(lins).forward(input, a);
          activation_forward<Act>(a.data(), a.data(), static_cast<std::size_t>(a.size()));
        } else {
          MatMap<T> z = c.z[I].view(R, w_out);
          boost::hana::at_c<I>(lins).forward(input, z);
          const T* act_in = z.data();  // no norm: the activation reads z (a copy of z would be one more pass)
          if constexpr (!kPlain) {
            MatMap<T> nrm = c.n[I].view(R, w_out);
            boost::hana::at_c<I>(norms).forward(z, nrm, mode, &boost::hana::at_c<I>(c.norm_caches));
            act_in = nrm.data();
          }
          activation_forward<Act>(act_in, a.data(), static_cast<std::size_t>(a.size()));
        }
      }
    });
  }

  /// Accumulates every parameter gradient (unless param_grads is false: a frozen MLP that only passes the
  /// gradient to its input); writes dx when given. x is the forward input.
  void backward(In<T> x, In<T> dy, Cache& c, Out<T>* dx = nullptr, bool param_grads = true) {
    const Eigen::Index R = c.rows;
    check_shape(dy, R, out_features, "Mlp::backward output gradient");
    require(param_grads || std::is_same_v<Norm, NoNorm>,
            "Mlp::backward: param_grads = false (a frozen MLP) is supported without norm layers only");
    // grad holds the gradient w.r.t. the current layer's output, walking backwards.
    boost::hana::for_each(boost::hana::reverse(boost::hana::to_tuple(layer_indices)), [&](auto i) {
      constexpr int I = decltype(i)::value;
      constexpr int w_in = boost::hana::at_c<I>(widths).value;
      constexpr int w_out = boost::hana::at_c<I + 1>(widths).value;
      const auto input = I == 0 ? CMatMap<T>(x.data(), R, w_in) : CMatMap<T>(c.a[I > 0 ? I - 1 : 0].data(), R, w_in);
      const T* g_ptr = I == depth - 1 ? dy.data() : grad_[I].data();
      if constexpr (I < depth - 1) {
        // g_ptr is d/d a_{I+1}: through Act and the norm to d/d z_I
        const CMatMap<T> a(c.a[I].data(), R, w_out);
        // the activation's input (ReLU in place: its output, which is positive where its input is)
        const T* pre = kInPlace ? a.data() : kPlain ? c.z[I].data() : c.n[I].data();
        if constexpr (kPlain) {  // d/d z_I in place of d/d a_{I+1} (grad_[I], written by layer I + 1)
          T* g = grad_[I].view(R, w_out).data();
          activation_backward<Act>(pre, a.data(), g, g, static_cast<std::size_t>(R * w_out));
          g_ptr = g;
        } else {
          const CMatMap<T> z(c.z[I].data(), R, w_out);
          MatMap<T> gn = gz_[I].view(R, w_out);
          activation_backward<Act>(pre, a.data(), g_ptr, gn.data(), static_cast<std::size_t>(gn.size()));
          MatMap<T> gzz = gzz_[I].view(R, w_out);
          Out<T> gzz_out(gzz);
          boost::hana::at_c<I>(norms).backward(z, gn, boost::hana::at_c<I>(c.norm_caches), &gzz_out);
          g_ptr = gzz.data();
        }
      }
      const CMatMap<T> g_out(g_ptr, R, w_out);
      if constexpr (I == 0) {
        boost::hana::at_c<I>(lins).backward(input, g_out, dx, param_grads);
      } else {
        MatMap<T> gin = grad_[I - 1].view(R, w_in);
        Out<T> gin_out(gin);
        boost::hana::at_c<I>(lins).backward(input, g_out, &gin_out, param_grads);
      }
    });
  }

  template <class F>
  void for_each_param(F&& f, const std::string& prefix = "") {
    boost::hana::for_each(layer_indices, [&](auto i) {
      constexpr int I = decltype(i)::value;
      boost::hana::at_c<I>(lins).for_each_param(f, prefix + "lins." + std::to_string(I) + ".");
    });
    boost::hana::for_each(hidden_indices, [&](auto i) {
      constexpr int I = decltype(i)::value;
      boost::hana::at_c<I>(norms).for_each_param(f, prefix + "norms." + std::to_string(I) + ".");
    });
  }
  template <class F>
  void for_each_buffer(F&& f, const std::string& prefix = "") {
    boost::hana::for_each(hidden_indices, [&](auto i) {
      constexpr int I = decltype(i)::value;
      boost::hana::at_c<I>(norms).for_each_buffer(f, prefix + "norms." + std::to_string(I) + ".");
    });
  }

 private:
  Cache scratch_;
  Workspace<T> grad_[depth], gz_[depth], gzz_[depth];
};

}  // namespace pprl::nn
