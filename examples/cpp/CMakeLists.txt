# The smallest program an RTC engineer would copy: a pyramid sensor, one frame, a
# derivative and an adjoint, from the installed package or from the source tree.
#
#   installed:   cmake -S examples/cpp -B b -DCMAKE_PREFIX_PATH=<prefix>
#   source tree: cmake -S examples/cpp -B b -DFWFS_RT_SOURCE_DIR=<fwfs_rt checkout>
cmake_minimum_required(VERSION 3.18)
project(fwfs_rt_example LANGUAGES CXX)

set(FWFS_RT_SOURCE_DIR "" CACHE PATH "fwfs_rt source tree for add_subdirectory (default: find_package)")
if(FWFS_RT_SOURCE_DIR)
  add_subdirectory(${FWFS_RT_SOURCE_DIR} fwfs_rt EXCLUDE_FROM_ALL)
else()
  find_package(fwfs_rt 0.1 REQUIRED)
endif()

add_executable(pyramid_example pyramid_example.cpp)
target_link_libraries(pyramid_example PRIVATE fwfs_rt::core)
