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

pprl_add_test(test_core test_core.cpp)
pprl_add_test(test_batch test_batch.cpp)
pprl_add_test(test_fps test_fps.cpp)
pprl_add_test(test_knn test_knn.cpp)
pprl_add_test(test_preprocess test_preprocess.cpp)
