# libFuzzer targets of the C API under ASan + UBSan (clang only: -fsanitize=fuzzer).
# Built and run by tests/test_fuzz.py (a short fixed budget, in CI) and bench/fuzz.py
# (longer runs):
#   cmake -S tests/fuzz -B build/fuzz -G Ninja -DCMAKE_CXX_COMPILER=clang++-14
#   cmake --build build/fuzz
# c_api.cpp is compiled into each target (not linked from libfwfs_rt) so that its code
# and the headers it includes are instrumented for coverage and the sanitizers.
cmake_minimum_required(VERSION 3.18)
project(fwfs_rt_fuzz LANGUAGES CXX)
set(FWFS_RT_SOURCE_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../.." CACHE PATH "fwfs_rt source tree")
if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "the fuzz targets need clang (libFuzzer): configure with -DCMAKE_CXX_COMPILER=clang++-14")
endif()
set(FWFS_RT_PYTHON OFF CACHE BOOL "" FORCE)
add_subdirectory(${FWFS_RT_SOURCE_DIR} fwfs_rt EXCLUDE_FROM_ALL)
file(STRINGS "${FWFS_RT_SOURCE_DIR}/CMakeLists.txt" _project REGEX "^project\\(fwfs_rt VERSION")
string(REGEX MATCH "VERSION ([0-9.]+)" _v "${_project}")
set(_sanitize -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
foreach(target fuzz_calibration fuzz_process)
  add_executable(${target} ${target}.cpp ${FWFS_RT_SOURCE_DIR}/cpp/src/c_api.cpp)
  target_compile_definitions(${target} PRIVATE FWFS_RT_VERSION="${CMAKE_MATCH_1}")
  target_include_directories(${target} PRIVATE ${FWFS_RT_SOURCE_DIR}/cpp/include)
  target_link_libraries(${target} PRIVATE fwfs_rt::fits)
  target_compile_options(${target} PRIVATE ${_sanitize} -g -O1 -Wall -Wextra -Wpedantic -Werror)
  target_link_options(${target} PRIVATE ${_sanitize})
endforeach()
