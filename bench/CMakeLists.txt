find_package(benchmark REQUIRED)
find_package(nanoflann QUIET)

add_executable(bench_kernels bench_kernels.cpp)
target_link_libraries(bench_kernels PRIVATE pprl::pprl pprl_build_flags benchmark::benchmark)
if(nanoflann_FOUND)
  target_link_libraries(bench_kernels PRIVATE nanoflann::nanoflann)
  target_compile_definitions(bench_kernels PRIVATE PPRL_BENCH_NANOFLANN=1)
endif()

add_executable(bench_nn bench_nn.cpp)
target_link_libraries(bench_nn PRIVATE pprl::pprl pprl_build_flags benchmark::benchmark)

add_executable(bench_encoder bench_encoder.cpp)
target_link_libraries(bench_encoder PRIVATE pprl::pprl pprl_build_flags benchmark::benchmark)

# Single-core FP32 FMA, bf16 dot-product and memory bandwidth peaks (the yardstick of the "% of peak" figures).
add_executable(bench_peak bench_peak.cpp)
target_link_libraries(bench_peak PRIVATE pprl::pprl pprl_build_flags benchmark::benchmark)

add_executable(bench_rl bench_rl.cpp)
target_link_libraries(bench_rl PRIVATE pprl::pprl pprl_build_flags benchmark::benchmark)
