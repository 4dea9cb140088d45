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
foreach(src IN LISTS PPRL_TEST_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  pprl_add_test(${name} ${src})
endforeach()

# With the oneDNN backend compiled in, the float-product tests run a second time on it (the backend is chosen
# at run time from PPRL_GEMM_BACKEND): the same assertions and PyTorch fixtures hold for both.
if(PPRL_WITH_ONEDNN)
  foreach(name IN ITEMS test_gemm test_bf16 test_nn_torch test_encoder test_encoder_torch test_aux test_aux_torch)
    add_test(NAME ${name}_onednn COMMAND ${name})
    set_tests_properties(${name}_onednn PROPERTIES ENVIRONMENT "PPRL_GEMM_BACKEND=onednn")
  endforeach()
endif()
