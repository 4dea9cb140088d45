add_executable(patch_demo patch_demo.cpp)
target_link_libraries(patch_demo PRIVATE pprl::pprl pprl_build_flags)

add_executable(padding_study padding_study.cpp)
target_link_libraries(padding_study PRIVATE pprl::pprl pprl_build_flags)

add_executable(train_pendulum train_pendulum.cpp)
target_link_libraries(train_pendulum PRIVATE pprl::pprl pprl_build_flags)
