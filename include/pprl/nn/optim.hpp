#pragma once
// Training utilities over a module's named parameters (anything with for_each_param): Adam with PyTorch's
// semantics, gradient-norm clipping, zeroing, Polyak averaging and parameter counting. One visitor serves the
// optimiser, the checkpoint code and the tests.
#include <array>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "pprl/nn/module.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// The hyperparameters an optimiser is built from (each takes those it has: Adam the betas and eps, Sgd the
/// momentum; both the learning rate and the weight decay).
struct OptimizerSettings {
  double lr = 1e-3, beta1 = 0.9, beta2 = 0.999, eps = 1e-8, momentum = 0.0, weight_decay = 0.0;
};

/// Sets every gradient of the module to zero.
template <class Module>
void zero_grad(Module& m) {
  m.for_each_param([](const std::string&, auto& p) { p.zero_grad(); });
}

/// Number of trainable scalars.
template <class Module>
std::int64_t count_parameters(Module& m) {
  std::int64_t n = 0;
  m.for_each_param([&](const std::string&, auto& p) { n += p.size(); });
  return n;
}

/// Scales all gradients so that their global L2 norm is at most max_norm (torch.nn.utils.clip_grad_norm_:
/// coefficient max_norm / (norm + 1e-6), clamped at 1). Returns the norm before clipping.
template <class... Modules>
double clip_grad_norm(double max_norm, Modules&... modules) {
  double sq = 0.0;
  auto accumulate = [&](const std::string&, auto& p) { sq += p.grad.template cast<double>().squaredNorm(); };
  (modules.for_each_param(accumulate), ...);
  const double norm = std::sqrt(sq);
  const double coef = std::min(1.0, max_norm / (norm + 1e-6));
  auto scale = [&](const std::string&, auto& p) {
    using T = typename std::decay_t<decltype(p.value)>::Scalar;
    p.grad *= static_cast<T>(coef);
  };
  (modules.for_each_param(scale), ...);
  return norm;
}

/// target = (1 - tau) * target + tau * source over parameters and buffers (the reference blends the whole
/// state_dict, BatchNorm running statistics included).
template <class Module>
void polyak_update(Module& target, Module& source, double tau) {
  std::vector<void*> src_params, src_buffers;
  source.for_each_param([&](const std::string&, auto& p) { src_params.push_back(&p); });
  source.for_each_buffer([&](const std::string&, auto& b) { src_buffers.push_back(&b); });
  std::size_t i = 0, j = 0;
  target.for_each_param([&](const std::string&, auto& p) {
    using P = std::decay_t<decltype(p)>;
    using T = typename decltype(p.value)::Scalar;
    const auto& s = *static_cast<P*>(src_params[i++]);
    p.value = (T(1) - static_cast<T>(tau)) * p.value + static_cast<T>(tau) * s.value;
  });
  target.for_each_buffer([&](const std::string&, auto& b) {
    using P = std::decay_t<decltype(b)>;
    using T = typename decltype(b.value)::Scalar;
    const auto& s = *static_cast<P*>(src_buffers[j++]);
    b.value = (T(1) - static_cast<T>(tau)) * b.value + static_cast<T>(tau) * s.value;
  });
}

/// Adam (torch.optim.Adam): bias-corrected moments, eps added to the corrected sqrt of the second moment,
/// optional L2 weight decay added to the gradient. The state is kept per parameter in visiting order.
template <class T = float>
class Adam {
 public:
  double lr = 1e-3, beta1 = 0.9, beta2 = 0.999, eps = 1e-8, weight_decay = 0.0;

  Adam() = default;
  explicit Adam(double learning_rate, double b1 = 0.9, double b2 = 0.999, double epsilon = 1e-8, double wd = 0.0)
      : lr(learning_rate), beta1(b1), beta2(b2), eps(epsilon), weight_decay(wd) {}
  explicit Adam(const OptimizerSettings& s) : Adam(s.lr, s.beta1, s.beta2, s.eps, s.weight_decay) {}
  using Scalar = T;

  /// One update of every parameter of the modules from their accumulated gradients.
  template <class... Modules>
  void step(Modules&... modules) {
    ++t_;
    std::size_t i = 0;
    const double bc1 = 1.0 - std::pow(beta1, static_cast<double>(t_));
    const double bc2 = 1.0 - std::pow(beta2, static_cast<double>(t_));
    const T step_size = static_cast<T>(lr / bc1);
    const T sqrt_bc2 = static_cast<T>(std::sqrt(bc2));
    auto update = [&](const std::string& name, Param<T>& p) {
      if (i == m_.size()) {
        m_.push_back(Mat<T>::Zero(p.value.rows(), p.value.cols()));
        v_.push_back(Mat<T>::Zero(p.value.rows(), p.value.cols()));
      }
      Mat<T>& m = m_[i];
      Mat<T>& v = v_[i];
      ++i;
      if (m.rows() != p.value.rows() || m.cols() != p.value.cols())
        throw ShapeError(pprl::detail::cat("Adam: parameter '", name, "' changed shape between steps"));
      // 1 - beta in double, then rounded once (as PyTorch passes the Python float to its kernels).
      const T b1 = static_cast<T>(beta1), b2 = static_cast<T>(beta2), wd = static_cast<T>(weight_decay);
      const T c1 = static_cast<T>(1.0 - beta1), c2 = static_cast<T>(1.0 - beta2);
      auto pv = p.value.array();
      auto g = p.grad.array();
      auto ma = m.array();
      auto va = v.array();
      if (weight_decay != 0.0) {
        ma = b1 * ma + c1 * (g + wd * pv);
        va = b2 * va + c2 * (g + wd * pv).square();
      } else {
        ma = b1 * ma + c1 * g;
        va = b2 * va + c2 * g.square();
      }
      pv -= step_size * ma / (va.sqrt() / sqrt_bc2 + static_cast<T>(eps));
    };
    (modules.for_each_param(update), ...);
  }
  /// Number of steps taken.
  std::int64_t steps() const { return t_; }
  /// First and second moments, in visiting order (for checkpoints).
  std::vector<Mat<T>>& first_moments() { return m_; }
  std::vector<Mat<T>>& second_moments() { return v_; }
  void set_steps(std::int64_t t) { t_ = t; }

  /// The state kept per parameter, as the checkpoints save it: slot k's values for every parameter in visiting
  /// order (empty before the first step), under the names PyTorch's Adam gives them; the second moments are
  /// never negative.
  static constexpr std::array<std::string_view, 2> slot_names{"exp_avg", "exp_avg_sq"};
  static constexpr bool slot_non_negative(std::size_t k) { return k == 1; }
  /// Whether the slot is kept (filled from the first step on): a checkpoint of a stepped optimiser has it.
  bool slot_kept(std::size_t) const { return true; }
  std::vector<Mat<T>>& slot(std::size_t k) { return k == 0 ? m_ : v_; }

 private:
  std::int64_t t_ = 0;
  std::vector<Mat<T>> m_, v_;
};

/// Stochastic gradient descent with momentum (torch.optim.SGD without dampening or Nesterov): the momentum
/// buffer starts as the first gradient, then buf = momentum buf + g; p -= lr buf (momentum 0: p -= lr g).
/// Optional L2 weight decay added to the gradient.
template <class T = float>
class Sgd {
 public:
  using Scalar = T;
  double lr = 1e-3, momentum = 0.0, weight_decay = 0.0;

  Sgd() = default;
  explicit Sgd(double learning_rate, double mom = 0.0, double wd = 0.0)
      : lr(learning_rate), momentum(mom), weight_decay(wd) {}
  explicit Sgd(const OptimizerSettings& s) : Sgd(s.lr, s.momentum, s.weight_decay) {}

  template <class... Modules>
  void step(Modules&... modules) {
    std::size_t i = 0;
    const bool first = t_ == 0;
    ++t_;
    auto update = [&](const std::string& name, Param<T>& p) {
      Mat<T> g = p.grad;
      if (weight_decay != 0.0) g += static_cast<T>(weight_decay) * p.value;
      if (momentum != 0.0) {
        if (i == buf_.size()) buf_.push_back(Mat<T>::Zero(p.value.rows(), p.value.cols()));
        Mat<T>& b = buf_[i];
        if (b.rows() != p.value.rows() || b.cols() != p.value.cols())
          throw ShapeError(pprl::detail::cat("Sgd: parameter '", name, "' changed shape between steps"));
        if (first)
          b = g;
        else
          b = static_cast<T>(momentum) * b + g;
        g = b;
      }
      ++i;
      p.value -= static_cast<T>(lr) * g;
    };
    (modules.for_each_param(update), ...);
  }
  std::int64_t steps() const { return t_; }
  void set_steps(std::int64_t t) { t_ = t; }
  static constexpr std::array<std::string_view, 1> slot_names{"momentum_buffer"};
  static constexpr bool slot_non_negative(std::size_t) { return false; }
  /// Without momentum there is no buffer, in the optimiser or in its checkpoints.
  bool slot_kept(std::size_t) const { return momentum != 0.0; }
  std::vector<Mat<T>>& slot(std::size_t) { return buf_; }

 private:
  std::int64_t t_ = 0;
  std::vector<Mat<T>> buf_;
};

namespace detail {
template <class T>
struct OneParam {  // the smallest module, for the concept below
  template <class F>
  void for_each_param(F&&, const std::string& = "");
  template <class F>
  void for_each_buffer(F&&, const std::string& = "");
};
}  // namespace detail

/// What Sac and the checkpoints need of an optimiser: built from OptimizerSettings, a step over any modules'
/// accumulated gradients, a step count, a learning rate `lr` that may change between steps (a schedule sets it,
/// as PyTorch's schedulers set a param group's lr), and its per-parameter state as named slots (slot k: one matrix per
/// parameter in visiting order, empty before the first step and in a slot the optimiser does not keep) that a
/// checkpoint saves and restores.
template <class O>
concept Optimizer = std::constructible_from<O, const OptimizerSettings&> && std::copyable<O> &&
    requires(O& o, const O& co, detail::OneParam<typename O::Scalar>& m, std::size_t k) {
      o.step(m);
      { co.steps() } -> std::convertible_to<std::int64_t>;
      o.set_steps(std::int64_t{});
      o.lr = 1.0;
      { co.lr } -> std::convertible_to<double>;
      { O::slot_names.size() } -> std::convertible_to<std::size_t>;
      { O::slot_non_negative(k) } -> std::convertible_to<bool>;
      { co.slot_kept(k) } -> std::convertible_to<bool>;
      { o.slot(k) } -> std::same_as<std::vector<Mat<typename O::Scalar>>&>;
    };
static_assert(Optimizer<Adam<float>> && Optimizer<Sgd<double>>);

}  // namespace pprl::nn
