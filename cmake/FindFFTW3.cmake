# Finds FFTW 3 in single and double precision with its threads libraries.
# Defines the imported targets FFTW3::fftw3 (double), FFTW3::fftw3f (float),
# each linked with its threads library.
find_path(FFTW3_INCLUDE_DIR fftw3.h)
find_library(FFTW3_LIB fftw3)
find_library(FFTW3F_LIB fftw3f)
find_library(FFTW3_THREADS_LIB fftw3_threads)
find_library(FFTW3F_THREADS_LIB fftw3f_threads)
include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(FFTW3
  REQUIRED_VARS FFTW3_INCLUDE_DIR FFTW3_LIB FFTW3F_LIB FFTW3_THREADS_LIB FFTW3F_THREADS_LIB
  REASON_FAILURE_MESSAGE
  "fwfs_rt needs FFTW 3 in single and double precision with threads (fftw3.h, libfftw3, libfftw3f, libfftw3_threads, libfftw3f_threads). On Debian/Ubuntu: apt-get install libfftw3-dev")
if(FFTW3_FOUND)
  find_package(Threads REQUIRED)
  if(NOT TARGET FFTW3::fftw3)
    add_library(FFTW3::fftw3 UNKNOWN IMPORTED)
    set_target_properties(FFTW3::fftw3 PROPERTIES IMPORTED_LOCATION "${FFTW3_LIB}"
      INTERFACE_INCLUDE_DIRECTORIES "${FFTW3_INCLUDE_DIR}"
      INTERFACE_LINK_LIBRARIES "${FFTW3_THREADS_LIB};Threads::Threads")
  endif()
  if(NOT TARGET FFTW3::fftw3f)
    add_library(FFTW3::fftw3f UNKNOWN IMPORTED)
    set_target_properties(FFTW3::fftw3f PROPERTIES IMPORTED_LOCATION "${FFTW3F_LIB}"
      INTERFACE_INCLUDE_DIRECTORIES "${FFTW3_INCLUDE_DIR}"
      INTERFACE_LINK_LIBRARIES "${FFTW3F_THREADS_LIB};Threads::Threads")
  endif()
endif()
mark_as_advanced(FFTW3_INCLUDE_DIR FFTW3_LIB FFTW3F_LIB FFTW3_THREADS_LIB FFTW3F_THREADS_LIB)
