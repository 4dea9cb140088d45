# The DART adapter (virtual depth cameras, manipulation tasks) and the example agents that learn them.
# Code that includes DART's headers is compiled without -march=native: DART's Eigen types were compiled with the
# default (16-byte) alignment, and AVX-512 code would lay out the same fixed-size members at 64 bytes (an ABI
# mismatch that corrupts joint properties). The programs that only include tasks.hpp keep the native flags.
add_library(pprl_dart_flags INTERFACE)
target_compile_options(pprl_dart_flags INTERFACE -Wall -Wextra)
if(PPRL_SANITIZE)
  target_compile_options(pprl_dart_flags INTERFACE -fsanitize=${_pprl_san} -fno-omit-frame-pointer)
  target_link_options(pprl_dart_flags INTERFACE -fsanitize=${_pprl_san})
endif()

find_package(PNG REQUIRED)  # pictures.hpp writes PNG through libpng
# The cameras intersect triangle meshes with Embree 3 (libembree-dev); robots come from URDF through DART's
# URDF loader (libdart-utils-urdf-dev). Both are required with the DART examples (scripts/setup.sh --with-dart).
# (assimp, whose scenes meshes.cpp builds in memory, comes with the dart target.)
find_package(embree 3 REQUIRED CONFIG)
find_package(DART 6.12 REQUIRED COMPONENTS collision-bullet utils-urdf CONFIG)
# The tasks are plug-ins (task_api.hpp, docs/dart-tasks.md): every file under tasks/ is one, listed by name in
# task_registry.cpp.
file(GLOB PPRL_DART_TASK_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/tasks/*.cpp)
add_library(pprl_dart STATIC camera.cpp meshes.cpp robot.cpp tasks.cpp task_registry.cpp ${PPRL_DART_TASK_SOURCES})
target_include_directories(pprl_dart PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(pprl_dart PUBLIC pprl::pprl PNG::PNG
                      PRIVATE dart dart-collision-bullet dart-utils-urdf embree pprl_dart_flags)
target_compile_features(pprl_dart PUBLIC cxx_std_20)

# What the programs share on their command lines (cli.hpp: options, parsing, run folders, the run's settings).
# CLI11 is header-only (Debian libcli11-dev).
add_library(pprl_dart_cli STATIC cli.cpp)
target_link_libraries(pprl_dart_cli PUBLIC pprl_dart PRIVATE pprl_build_flags)

# The programs: train, evaluate, look (they include no DART header: native flags).
foreach(prog train evaluate look)
  add_executable(${prog} ${prog}.cpp)
  target_link_libraries(${prog} PRIVATE pprl_dart_cli pprl_build_flags)
endforeach()
# train over MPI ranks (mpirun -np R train ...) when PPRL_WITH_MPI is on
if(TARGET pprl::mpi)
  target_link_libraries(train PRIVATE pprl::mpi)
endif()

if(PPRL_BUILD_TESTS)
  find_package(doctest REQUIRED)
  add_executable(test_dart test_dart.cpp test_cli.cpp)
  target_link_libraries(test_dart PRIVATE pprl_dart_cli dart dart-collision-bullet dart-utils-urdf doctest::doctest
                        pprl_dart_flags)
  add_test(NAME test_dart COMMAND test_dart)
endif()

if(PPRL_BUILD_BENCHMARKS)
  find_package(benchmark REQUIRED)
  add_executable(bench_camera bench_camera.cpp)
  target_link_libraries(bench_camera PRIVATE pprl_dart dart dart-collision-bullet dart-utils-urdf benchmark::benchmark
                        pprl_dart_flags)
  # the agents' update alone (includes no DART header: native flags)
  add_executable(bench_agents bench_agents.cpp)
  target_link_libraries(bench_agents PRIVATE pprl_dart benchmark::benchmark pprl_build_flags)
  # SAC updates over MPI ranks (mpirun -np R bench_mpi ...): the DART agents' types, no DART. Built where it
  # always was, build/<dir>/examples/bench_mpi (scripts/bench_mpi.sh).
  if(TARGET pprl::mpi)
    add_executable(bench_mpi bench_mpi.cpp)
    target_link_libraries(bench_mpi PRIVATE pprl_dart_cli pprl::mpi benchmark::benchmark pprl_build_flags)
    set_target_properties(bench_mpi PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/..)
  endif()
endif()
