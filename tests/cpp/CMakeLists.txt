# C++ tests of the core, built and run by tests/test_cpp.py.
cmake_minimum_required(VERSION 3.18)
project(fwfs_rt_cpp_tests LANGUAGES CXX)
set(FWFS_RT_SOURCE_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../.." CACHE PATH "fwfs_rt source tree")
add_subdirectory(${FWFS_RT_SOURCE_DIR} fwfs_rt EXCLUDE_FROM_ALL)
find_package(Threads REQUIRED)
add_executable(test_core test_core.cpp)
target_link_libraries(test_core PRIVATE fwfs_rt::core Threads::Threads)
target_compile_options(test_core PRIVATE -Wall -Wextra -Wpedantic -Werror)
# calibration files (fwfs/calibration_file.hpp, cfitsio), built and run by
# tests/test_calibration_file.py
if(TARGET fwfs_rt::fits)
  add_executable(test_calibration_file test_calibration_file.cpp)
  target_link_libraries(test_calibration_file PRIVATE fwfs_rt::fits)
  target_compile_options(test_calibration_file PRIVATE -Wall -Wextra -Wpedantic -Werror)
endif()
