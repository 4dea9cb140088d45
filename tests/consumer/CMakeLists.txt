# A downstream project: finds the installed pprl package and links pprl::pprl.
cmake_minimum_required(VERSION 3.20)
project(pprl_consumer LANGUAGES CXX)
find_package(pprl 0.1 REQUIRED CONFIG)
add_executable(pprl_consumer main.cpp)
target_link_libraries(pprl_consumer PRIVATE pprl::pprl)
target_compile_options(pprl_consumer PRIVATE -Wall -Wextra -Werror)
