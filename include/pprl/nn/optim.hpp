#pragma once
// Training utilities over a module's named parameters (anything with for_each_param): Adam with PyTorch's
// semantics, gradient-norm clipping, zeroing, Polyak averaging and parameter counting. One visitor serves the
// optimiser, the checkpoint code and the tests.
#include <cmath>
#include <string>
#include <vector>

#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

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

 private:
  std::int64_t t_ = 0;
  std::vector<Mat<T>> m_, v_;
};

}  // namespace pprl::nn
