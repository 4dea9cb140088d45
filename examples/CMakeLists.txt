add_executable(patch_demo patch_demo.cpp)
target_link_libraries(patch_demo PRIVATE pprl::pprl pprl_build_flags)

add_executable(padding_study padding_study.cpp)
target_link_libraries(padding_study PRIVATE pprl::pprl pprl_build_flags)

add_executable(train_pendulum train_pendulum.cpp)
target_link_libraries(train_pendulum PRIVATE pprl::pprl pprl_build_flags)

# The DART examples: AUTO builds them when DART 6.12 is installed (scripts/setup.sh --with-dart), ON requires it.
set(PPRL_DART AUTO CACHE STRING "Build the DART examples: AUTO, ON or OFF")
if(NOT PPRL_DART STREQUAL "OFF")
  if(PPRL_DART STREQUAL "ON")
    find_package(DART 6.12 REQUIRED COMPONENTS collision-bullet CONFIG)
  else()
    find_package(DART 6.12 QUIET COMPONENTS collision-bullet CONFIG)
  endif()
  if(DART_FOUND)
    add_subdirectory(dart)
  else()
    message(STATUS "pprl: DART 6.12 not found, the DART examples are not built (scripts/setup.sh --with-dart)")
  endif()
endif()
