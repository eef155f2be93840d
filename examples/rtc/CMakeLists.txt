# The RTC example: rtc_loop, a C program that runs the fwfs_rt pipeline (C API, target
# fwfs_rt::c) between two shared-memory rings (shm_ring.h), from the installed package
# or from the source tree.
#
#   installed:   cmake -S examples/rtc -B b -DCMAKE_PREFIX_PATH=<prefix>
#   source tree: cmake -S examples/rtc -B b -DFWFS_RT_SOURCE_DIR=<fwfs_rt checkout>
#   in a parent project that has added fwfs_rt: add_subdirectory(<checkout>/examples/rtc)
#
# The project is C only: the library carries its C++ dependencies. C11 for the atomics
# of shm_ring.h; POSIX shared memory (shm_open, in librt on older C libraries).
cmake_minimum_required(VERSION 3.18)
project(fwfs_rt_rtc_example LANGUAGES C)

set(FWFS_RT_SOURCE_DIR "" CACHE PATH "fwfs_rt source tree for add_subdirectory (default: find_package)")
if(TARGET fwfs_rt::c)
  # a parent project added the fwfs_rt source tree before this directory
elseif(FWFS_RT_SOURCE_DIR)
  add_subdirectory(${FWFS_RT_SOURCE_DIR} fwfs_rt EXCLUDE_FROM_ALL)
  if(NOT TARGET fwfs_rt::c)
    message(FATAL_ERROR "fwfs_rt::c was not built: it needs cfitsio (FWFS_RT_FITS=ON) and FWFS_RT_PYTHON=OFF")
  endif()
else()
  find_package(fwfs_rt 0.1 REQUIRED COMPONENTS c)
endif()

add_executable(rtc_loop rtc_loop.c shm_ring.h)
set_target_properties(rtc_loop PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_link_libraries(rtc_loop PRIVATE fwfs_rt::c)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(rtc_loop PRIVATE -Wall -Wextra -Wpedantic)
endif()
find_library(FWFS_RT_EXAMPLE_LIBRT rt)
if(FWFS_RT_EXAMPLE_LIBRT)
  target_link_libraries(rtc_loop PRIVATE ${FWFS_RT_EXAMPLE_LIBRT})
endif()
