// Uses the installed headers: FPS + kNN on a small ragged batch; exits non-zero if anything is off.
#include <pprl/pprl.hpp>

#include <cstdio>

int main() {
  pprl::Rng rng(3);
  pprl::CloudBatch<6> batch;
  for (pprl::Index n : {800, 64}) {
    std::vector<float> v(static_cast<std::size_t>(n * 6));
    for (auto& x : v) x = static_cast<float>(rng.uniform());
    batch.push_back({v.data(), n});
  }
  batch.validate();
  const auto centres = pprl::kernels::fps_batch(batch.view(), pprl::kernels::FpsOptions{});
  const auto groups = pprl::kernels::knn_batch<32>(batch.view(), centres);
  const bool ok = centres.count(0) == 50 && centres.count(1) == 4 && groups.size() == 54 * 32 &&
                  groups[0] == centres.values[0];
  // a product on every backend the installed package offers (oneDNN when it was built with PPRL_WITH_ONEDNN)
  bool products_ok = true;
  for (const auto backend : {pprl::nn::GemmBackend::builtin, pprl::nn::GemmBackend::onednn}) {
    if (backend == pprl::nn::GemmBackend::onednn && !pprl::nn::have_onednn()) continue;
    pprl::nn::set_gemm_backend(backend);
    pprl::nn::Mat<float> a = pprl::nn::Mat<float>::Ones(64, 40), b = pprl::nn::Mat<float>::Ones(40, 48), c(64, 48);
    pprl::nn::matmul_nn<float>(a, b, c);
    products_ok = products_ok && (c.array() == 40.0f).all();
    std::printf("pprl consumer: gemm backend %s %s\n", pprl::nn::to_string(backend), products_ok ? "ok" : "FAIL");
  }
  std::printf("pprl consumer: %lld centres, %s\n", static_cast<long long>(centres.values.size()), ok ? "ok" : "FAIL");
  return ok && products_ok ? 0 : 1;
}
