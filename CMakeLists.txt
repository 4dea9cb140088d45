cmake_minimum_required(VERSION 3.20)
project(pprl VERSION 0.1.0 DESCRIPTION "PointPatchRL: reinforcement learning on point clouds, header-only C++20"
        LANGUAGES CXX)

set(PPRL_IS_TOP_LEVEL OFF)
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(PPRL_IS_TOP_LEVEL ON)
endif()

option(PPRL_BUILD_TESTS "Build the doctest suite" ${PPRL_IS_TOP_LEVEL})
option(PPRL_BUILD_BENCHMARKS "Build the Google Benchmark binaries" ${PPRL_IS_TOP_LEVEL})
option(PPRL_BUILD_EXAMPLES "Build the examples" ${PPRL_IS_TOP_LEVEL})
option(PPRL_NATIVE "Compile tests, benchmarks and examples with -march=native" ON)
option(PPRL_OPENMP "Spread clouds of a batch over threads with OpenMP" ON)
option(PPRL_WITH_ONEDNN "Offer oneDNN (libdnnl-dev) as a GEMM backend (pprl::nn::set_gemm_backend)" OFF)
option(PPRL_WITH_MPI "Offer data-parallel training over MPI ranks (libopenmpi-dev): the pprl::mpi target" OFF)
set(PPRL_SANITIZE "" CACHE STRING "Sanitizers for tests/benches/examples, e.g. 'address;undefined'")

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(xtl REQUIRED)
find_package(xsimd REQUIRED)
find_package(Boost 1.71 REQUIRED)
if(PPRL_OPENMP)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
endif()
if(PPRL_WITH_ONEDNN)
  find_package(dnnl 2.6 REQUIRED CONFIG)
endif()
if(PPRL_WITH_MPI)
  find_package(MPI REQUIRED COMPONENTS CXX)
endif()

add_library(pprl INTERFACE)
add_library(pprl::pprl ALIAS pprl)
target_include_directories(pprl INTERFACE
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_compile_features(pprl INTERFACE cxx_std_20)
target_link_libraries(pprl INTERFACE Eigen3::Eigen xsimd Boost::headers)
if(PPRL_OPENMP)
  target_link_libraries(pprl INTERFACE OpenMP::OpenMP_CXX)
  target_compile_definitions(pprl INTERFACE PPRL_HAVE_OPENMP=1)
endif()
if(PPRL_WITH_ONEDNN)
  # still header-only: consumers link oneDNN's shared library through this target
  target_link_libraries(pprl INTERFACE DNNL::dnnl)
  target_compile_definitions(pprl INTERFACE PPRL_HAVE_ONEDNN=1)
endif()
set_target_properties(pprl PROPERTIES EXPORT_NAME pprl)

# pprl/mpi/mpi.hpp, the Collective over MPI: a target of its own, so that the core stays free of MPI.
if(PPRL_WITH_MPI)
  add_library(pprl_mpi INTERFACE)
  add_library(pprl::mpi ALIAS pprl_mpi)
  target_link_libraries(pprl_mpi INTERFACE pprl MPI::MPI_CXX)
  target_compile_definitions(pprl_mpi INTERFACE PPRL_HAVE_MPI=1)
  set_target_properties(pprl_mpi PROPERTIES EXPORT_NAME mpi)
endif()

# Flags for our own binaries (tests, benches, examples); the library itself imposes none.
add_library(pprl_build_flags INTERFACE)
target_compile_options(pprl_build_flags INTERFACE -Wall -Wextra -Wpedantic)
# GCC 12 reports its own AVX-512 intrinsics (the self-initialised _mm512_undefined_* temporaries) as
# (maybe-)uninitialized (GCC bug 105593), in Eigen's and xsimd's kernels as in ours.
target_compile_options(pprl_build_flags INTERFACE
  $<$<CXX_COMPILER_ID:GNU>:-Wno-maybe-uninitialized -Wno-uninitialized>)
if(PPRL_NATIVE)
  target_compile_options(pprl_build_flags INTERFACE -march=native)
endif()
if(PPRL_SANITIZE)
  string(REPLACE ";" "," _pprl_san "${PPRL_SANITIZE}")
  target_compile_options(pprl_build_flags INTERFACE -fsanitize=${_pprl_san} -fno-omit-frame-pointer
                         -fno-sanitize-recover=all)
  target_link_options(pprl_build_flags INTERFACE -fsanitize=${_pprl_san})
endif()

install(DIRECTORY include/pprl DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(TARGETS pprl EXPORT pprlTargets)
if(PPRL_WITH_MPI)
  install(TARGETS pprl_mpi EXPORT pprlTargets)
endif()
set(PPRL_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/pprl)
install(EXPORT pprlTargets NAMESPACE pprl:: DESTINATION ${PPRL_CMAKE_DIR})
configure_package_config_file(cmake/pprlConfig.cmake.in ${PROJECT_BINARY_DIR}/pprlConfig.cmake
  INSTALL_DESTINATION ${PPRL_CMAKE_DIR})
write_basic_package_version_file(${PROJECT_BINARY_DIR}/pprlConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMajorVersion ARCH_INDEPENDENT)
install(FILES ${PROJECT_BINARY_DIR}/pprlConfig.cmake ${PROJECT_BINARY_DIR}/pprlConfigVersion.cmake
  DESTINATION ${PPRL_CMAKE_DIR})

if(PPRL_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(PPRL_BUILD_BENCHMARKS)
  add_subdirectory(bench)
endif()
if(PPRL_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
