cmake_minimum_required(VERSION 3.18)
project(fwfs_rt VERSION 0.1.0 LANGUAGES CXX)

# The core is header-only: target fwfs_rt::core (interface library) carries the
# include path, C++17, Eigen and FFTW (float and double, with threads). Target
# fwfs_rt::fits adds cfitsio for calibration files (fwfs/calibration_file.hpp, the one
# header that needs it).
option(FWFS_RT_PYTHON "Build the pybind11 extension fwfs_rt._core" ${SKBUILD})
option(FWFS_RT_FITS "Build the target fwfs_rt::fits (calibration files; needs cfitsio)" ON)
option(FWFS_RT_WERROR "Treat compiler warnings as errors" OFF)
option(FWFS_RT_NATIVE "Compile the extension for this machine's CPU (-march=native); off: portable" OFF)

# The package compiles one library (fwfs_rt::c): a stand-alone configure without a build
# type would build it unoptimised, so Release is the default here.
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type (default Release)" FORCE)
endif()

list(APPEND CMAKE_MODULE_PATH "${CMAKE_CURRENT_SOURCE_DIR}/cmake")
find_package(Eigen3 3.3 NO_MODULE)
if(NOT Eigen3_FOUND)
  message(FATAL_ERROR "fwfs_rt needs Eigen 3.3 or newer (Eigen3Config.cmake not found). "
                      "On Debian/Ubuntu: apt-get install libeigen3-dev")
endif()
find_package(FFTW3 REQUIRED)
# std::thread (the worker pool, fwfs/pool.hpp)
find_package(Threads REQUIRED)

add_library(fwfs_rt_core INTERFACE)
add_library(fwfs_rt::core ALIAS fwfs_rt_core)
set_target_properties(fwfs_rt_core PROPERTIES EXPORT_NAME core)
target_compile_features(fwfs_rt_core INTERFACE cxx_std_17)
target_include_directories(fwfs_rt_core INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/cpp/include>
  $<INSTALL_INTERFACE:include>)
target_link_libraries(fwfs_rt_core INTERFACE Eigen3::Eigen FFTW3::fftw3 FFTW3::fftw3f Threads::Threads)

# fwfs_rt::fits = fwfs_rt::core + cfitsio. Required by the stand-alone C++ build unless
# FWFS_RT_FITS=OFF; the Python extension does not use it, so its build only looks.
set(FWFS_RT_HAS_FITS OFF)
if(FWFS_RT_FITS)
  find_package(CFITSIO)
  if(CFITSIO_FOUND)
    add_library(fwfs_rt_fits INTERFACE)
    add_library(fwfs_rt::fits ALIAS fwfs_rt_fits)
    set_target_properties(fwfs_rt_fits PROPERTIES EXPORT_NAME fits)
    target_link_libraries(fwfs_rt_fits INTERFACE fwfs_rt::core CFITSIO::cfitsio)
    set(FWFS_RT_HAS_FITS ON)
  elseif(NOT FWFS_RT_PYTHON)
    message(FATAL_ERROR "fwfs_rt::fits (calibration files) needs cfitsio, which was not found. "
                        "On Debian/Ubuntu: apt-get install libcfitsio-dev; or configure with "
                        "-DFWFS_RT_FITS=OFF to build without fwfs_rt::fits")
  endif()
endif()

function(fwfs_rt_warnings tgt)
  if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(${tgt} PRIVATE -Wall -Wextra -Wpedantic)
    if(FWFS_RT_WERROR)
      target_compile_options(${tgt} PRIVATE -Werror)
    endif()
  endif()
endfunction()

# fwfs_rt::c: the C API (cpp/include/fwfs_rt.h, cpp/src/c_api.cpp), a shared library
# libfwfs_rt holding a float32 fwfs::Pipeline behind an opaque pointer, for real-time
# controllers written in C. Built in the stand-alone configuration (not in the Python
# wheel) when fwfs_rt::fits is there. Its C++ dependencies (libstdc++, FFTW, cfitsio)
# are private: the library records them as its own DT_NEEDED, so a project with
# LANGUAGES C links it with the C compiler alone. Symbols are hidden (-fvisibility=hidden)
# but for the fwfs_* functions the header marks; a version script also keeps the
# template code of the C++ standard library (default visibility) out of the export table.
# SONAME: libfwfs_rt.so.MAJOR, or libfwfs_rt.so.0.MINOR before 1.0 (a 0.x minor release
# may change the ABI).
set(FWFS_RT_HAS_C OFF)
if(NOT FWFS_RT_PYTHON AND FWFS_RT_HAS_FITS)
  add_library(fwfs_rt_c SHARED cpp/src/c_api.cpp)
  add_library(fwfs_rt::c ALIAS fwfs_rt_c)
  if(PROJECT_VERSION_MAJOR EQUAL 0)
    set(_fwfs_rt_soversion "0.${PROJECT_VERSION_MINOR}")
  else()
    set(_fwfs_rt_soversion "${PROJECT_VERSION_MAJOR}")
  endif()
  set_target_properties(fwfs_rt_c PROPERTIES
    EXPORT_NAME c
    OUTPUT_NAME fwfs_rt
    VERSION ${PROJECT_VERSION}
    SOVERSION ${_fwfs_rt_soversion}
    CXX_VISIBILITY_PRESET hidden
    VISIBILITY_INLINES_HIDDEN ON)
  target_compile_definitions(fwfs_rt_c PRIVATE FWFS_RT_VERSION="${PROJECT_VERSION}")
  target_include_directories(fwfs_rt_c PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/cpp/include>
    $<INSTALL_INTERFACE:include>)
  target_link_libraries(fwfs_rt_c PRIVATE fwfs_rt::fits)
  fwfs_rt_warnings(fwfs_rt_c)
  if(CMAKE_SYSTEM_NAME STREQUAL "Linux")
    set(_fwfs_rt_map "${CMAKE_CURRENT_BINARY_DIR}/fwfs_rt_c.map")
    file(CONFIGURE OUTPUT "${_fwfs_rt_map}" CONTENT "{\n  global: fwfs_*;\n  local: *;\n};\n")
    target_link_options(fwfs_rt_c PRIVATE "LINKER:--version-script=${_fwfs_rt_map}")
    set_property(TARGET fwfs_rt_c APPEND PROPERTY LINK_DEPENDS "${_fwfs_rt_map}")
  endif()
  set(FWFS_RT_HAS_C ON)
endif()

if(FWFS_RT_PYTHON)
  find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
  find_package(pybind11 CONFIG REQUIRED)
  pybind11_add_module(_core MODULE WITH_SOABI cpp/src/bindings.cpp)
  target_link_libraries(_core PRIVATE fwfs_rt::core)
  fwfs_rt_warnings(_core)
  if(FWFS_RT_NATIVE)
    target_compile_options(_core PRIVATE -march=native)
  endif()
  install(TARGETS _core LIBRARY DESTINATION fwfs_rt)
else()
  # Stand-alone C++ install: headers plus a CMake package (find_package(fwfs_rt)).
  include(GNUInstallDirs)
  include(CMakePackageConfigHelpers)
  install(DIRECTORY cpp/include/fwfs DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
  install(TARGETS fwfs_rt_core EXPORT fwfs_rtTargets)
  if(FWFS_RT_HAS_FITS)
    install(TARGETS fwfs_rt_fits EXPORT fwfs_rtTargets)
  endif()
  if(FWFS_RT_HAS_C)
    install(TARGETS fwfs_rt_c EXPORT fwfs_rtTargets
            LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
            ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
            RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
    install(FILES cpp/include/fwfs_rt.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
  endif()
  install(EXPORT fwfs_rtTargets NAMESPACE fwfs_rt::
          DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/fwfs_rt)
  configure_package_config_file(cmake/fwfs_rtConfig.cmake.in
    ${CMAKE_CURRENT_BINARY_DIR}/fwfs_rtConfig.cmake
    INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/fwfs_rt)
  write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/fwfs_rtConfigVersion.cmake
    COMPATIBILITY SameMajorVersion ARCH_INDEPENDENT)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/fwfs_rtConfig.cmake
                ${CMAKE_CURRENT_BINARY_DIR}/fwfs_rtConfigVersion.cmake
                cmake/FindFFTW3.cmake
                cmake/FindCFITSIO.cmake
          DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/fwfs_rt)
endif()
