find_package(doctest REQUIRED)

add_library(pprl_test_main OBJECT test_main.cpp)
target_link_libraries(pprl_test_main PUBLIC doctest::doctest pprl::pprl pprl_build_flags)
target_compile_options(pprl_test_main PUBLIC -Werror)
target_compile_definitions(pprl_test_main PUBLIC PPRL_TEST_DATA_DIR="${CMAKE_CURRENT_SOURCE_DIR}/data")

# One executable per component, each a CTest test.
function(pprl_add_test name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE pprl_test_main)
  add_test(NAME ${name} COMMAND ${name})
endfunction()

file(GLOB PPRL_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
list(REMOVE_ITEM PPRL_TEST_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/test_main.cpp)
set(_pprl_known_tests test_mpi)  # mpi/test_mpi.cpp, with PPRL_WITH_MPI
foreach(src IN LISTS PPRL_TEST_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  list(APPEND _pprl_known_tests ${name})
endforeach()
# PPRL_TESTS: build only these test executables (e.g. the sanitizer build of scripts/test.sh); empty: all of them.
set(PPRL_TESTS "" CACHE STRING "Test executables to build (test_core;test_io;...); empty builds every one")
foreach(name IN LISTS PPRL_TESTS)
  if(NOT name IN_LIST _pprl_known_tests)
    message(FATAL_ERROR "PPRL_TESTS names '${name}', which is not a test (known: ${_pprl_known_tests})")
  endif()
endforeach()
foreach(src IN LISTS PPRL_TEST_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  if(NOT PPRL_TESTS OR name IN_LIST PPRL_TESTS)
    pprl_add_test(${name} ${src})
  endif()
endforeach()

# With the oneDNN backend compiled in, the float-product tests run a second time on it (the backend is chosen
# at run time from PPRL_GEMM_BACKEND): the same assertions and PyTorch fixtures hold for both.
if(PPRL_WITH_ONEDNN)
  foreach(name IN ITEMS test_gemm test_bf16 test_nn_torch test_encoder test_encoder_torch test_aux test_aux_torch)
    if(NOT TARGET ${name})
      continue()
    endif()
    add_test(NAME ${name}_onednn COMMAND ${name})
    set_tests_properties(${name}_onednn PROPERTIES ENVIRONMENT "PPRL_GEMM_BACKEND=onednn")
  endforeach()
endif()

# Data-parallel training over MPI ranks (PPRL_WITH_MPI): the same test binary on 2 and on 3 ranks over loopback,
# one thread each, and a rank killed in the middle of a run (tests/mpi/kill_rank.sh).
if(PPRL_WITH_MPI AND (NOT PPRL_TESTS OR test_mpi IN_LIST PPRL_TESTS))
  add_executable(test_mpi mpi/test_mpi.cpp)
  target_include_directories(test_mpi PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(test_mpi PRIVATE pprl::mpi doctest::doctest pprl_build_flags)
  target_compile_options(test_mpi PRIVATE -Werror)
  # Open MPI's mpiexec: --oversubscribe runs more ranks than cores, --allow-run-as-root lets CI (root) run it
  set(PPRL_MPIEXEC_FLAGS "--oversubscribe;--allow-run-as-root" CACHE STRING "mpiexec flags of the MPI tests")
  # containers: no cross-memory attach (ptrace is often not allowed) and a small /dev/shm; Open MPI's shared-memory
  # transport then copies through its buffers, kept in /tmp
  set(_pprl_mpi_env "OMP_NUM_THREADS=1;OMPI_MCA_btl_vader_single_copy_mechanism=none;OMPI_MCA_btl_vader_backing_directory=/tmp")
  foreach(np IN ITEMS 2 3)
    add_test(NAME test_mpi_np${np}
             COMMAND ${MPIEXEC_EXECUTABLE} ${PPRL_MPIEXEC_FLAGS} ${MPIEXEC_NUMPROC_FLAG} ${np} $<TARGET_FILE:test_mpi>)
    set_tests_properties(test_mpi_np${np} PROPERTIES ENVIRONMENT "${_pprl_mpi_env}" TIMEOUT 900 PROCESSORS ${np})
  endforeach()
  add_test(NAME test_mpi_kill_rank
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/mpi/kill_rank.sh ${MPIEXEC_EXECUTABLE} "${PPRL_MPIEXEC_FLAGS}"
                   $<TARGET_FILE:test_mpi>)
  set_tests_properties(test_mpi_kill_rank PROPERTIES ENVIRONMENT "${_pprl_mpi_env}" TIMEOUT 600 PROCESSORS 2)
endif()
