#pragma once
// Shared by the tests against the PyTorch reference models (tools/gen_encoder_fixtures.py,
// tools/gen_aux_fixtures.py): the scripts' closed-form parameter values, and the comparison of every
// parameter's gradient with a fixture (in full for small parameters; a strided sample plus the Frobenius norm
// for large ones).
#include <doctest/doctest.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <numbers>
#include <string>

#include "nn_testing.hpp"

namespace pprl::test {

inline std::uint32_t crc32(const std::string& s) {
  std::uint32_t c = 0xFFFFFFFFu;
  for (unsigned char ch : s) {
    c ^= ch;
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return c ^ 0xFFFFFFFFu;
}

/// The scripts' deterministic_value: an exact integer phase, libm sin, a scale per kind of parameter.
template <class Module>
void fill_deterministic(Module& m) {
  m.for_each_param([](const std::string& name, nn::Param<float>& p) {
    const std::uint32_t crc = crc32(name);
    const bool norm_weight = p.shape.size() == 1 && name.size() > 7 && name.ends_with(".weight");
    const bool bias = name.ends_with("bias");
    const double scale = p.shape.size() == 2 ? 1.0 / std::sqrt(static_cast<double>(p.shape[1])) : 0.1;
    for (Eigen::Index i = 0; i < p.size(); ++i) {
      const auto k = static_cast<std::uint32_t>(i + 1);
      const std::uint32_t u = crc + 2654435769u * (k * k);
      const double s = std::sin(static_cast<double>(u) * (2.0 * std::numbers::pi / 4294967296.0));
      const double v = norm_weight ? 1.0 + 0.1 * s : bias ? 0.1 * s : scale * s;
      p.value.data()[i] = static_cast<float>(v);
    }
  });
}

/// Compares the gradient of every parameter of m that the fixture has ("grad.<name>" in full, or
/// "grad_sample.<name>" at "grad_index.<name>" plus "grad_norm.<name>") within tol(name); a gradient that is
/// zero in exact arithmetic (|ref| < 2e-4 everywhere) is checked for smallness only. Parameters the fixture
/// lacks are skipped when `skip(name)` says so and are an error otherwise. Returns how many were checked.
template <class Module>
int check_gradients(const io::SafeTensors& st, Module& enc, const std::function<double(const std::string&)>& tol_of,
                    const std::function<bool(const std::string&)>& skip = {}) {
  int checked = 0;
  enc.for_each_param([&](const std::string& n, nn::Param<float>& p) {
    INFO("parameter ", n);
    if (skip && skip(n)) return;
    const double tol = tol_of(n);
    if (st.contains("grad." + n)) {
      const auto ref = pprl::test::tensor(st, "grad." + n, p.value.rows(), p.value.cols());
      if (ref.cwiseAbs().maxCoeff() < 2e-4f) {  // zero in exact arithmetic
        CHECK(p.grad.cwiseAbs().maxCoeff() < 2e-4f);
      } else {
        PPRL_CHECK_CLOSE(p.grad, ref, tol);
      }
    } else {
      const auto idx = st.get<std::int64_t>("grad_index." + n);
      const auto ref = st.get<float>("grad_sample." + n);
      Mat<float> ours(1, static_cast<Eigen::Index>(idx.size())), theirs(1, static_cast<Eigen::Index>(idx.size()));
      for (std::size_t i = 0; i < idx.size(); ++i) {
        ours(0, static_cast<Eigen::Index>(i)) = p.grad.data()[idx[i]];
        theirs(0, static_cast<Eigen::Index>(i)) = ref[i];
      }
      PPRL_CHECK_CLOSE(ours, theirs, tol);
      if (std::getenv("PPRL_DEBUG")) {
        Eigen::Index w, w0;
        (ours - theirs).cwiseAbs().maxCoeff(&w0, &w);
        std::printf("%s worst sample %ld (flat %ld): %g vs %g, max |ref| %g\n", n.c_str(), (long)w, (long)idx[w], ours(0, w), theirs(0, w), theirs.cwiseAbs().maxCoeff());
      }
      const double norm = st.get<double>("grad_norm." + n)[0];
      CHECK(p.grad.template cast<double>().norm() == doctest::Approx(norm).epsilon(tol));
    }
    ++checked;
  });
  return checked;
}

}  // namespace pprl::test
