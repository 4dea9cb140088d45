#pragma once
// The GEMM backend and matmul precision a benchmark runs with, as its "gemm" argument: 0 built-in FP32,
// 1 built-in bf16, 2 oneDNN FP32, 3 oneDNN bf16 (2 and 3 only in a build with PPRL_WITH_ONEDNN). The run's
// label names the mode; the previous settings come back when the benchmark ends.
#include <benchmark/benchmark.h>

#include <string>
#include <vector>

#include "pprl/nn/gemm.hpp"

namespace pprl::bench {

inline std::vector<std::int64_t> gemm_modes() {
  if (nn::have_onednn()) return {0, 1, 2, 3};
  return {0, 1};
}

class GemmMode {
 public:
  GemmMode(benchmark::State& state, std::int64_t mode)
      : backend_(nn::gemm_backend()), precision_(nn::matmul_precision()) {
    const auto backend = mode >= 2 ? nn::GemmBackend::onednn : nn::GemmBackend::builtin;
    const auto precision = mode % 2 ? nn::MatmulPrecision::bf16 : nn::MatmulPrecision::fp32;
    nn::set_gemm_backend(backend);
    nn::set_matmul_precision(precision);
    state.SetLabel(std::string(nn::to_string(backend)) + "/" + nn::to_string(precision));
  }
  ~GemmMode() {
    nn::set_gemm_backend(backend_);
    nn::set_matmul_precision(precision_);
  }
  GemmMode(const GemmMode&) = delete;
  GemmMode& operator=(const GemmMode&) = delete;

 private:
  nn::GemmBackend backend_;
  nn::MatmulPrecision precision_;
};

}  // namespace pprl::bench
