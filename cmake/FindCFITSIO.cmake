# Finds cfitsio (the FITS library that fwfs/calibration_file.hpp needs).
# Defines CFITSIO_FOUND, CFITSIO_VERSION and the imported target CFITSIO::cfitsio.
# pkg-config's cfitsio.pc, when there is one, gives the search hints; fitsio.h and
# libcfitsio (the shared library) are then found by path, so a cfitsio without
# pkg-config is found too (set CFITSIO_ROOT or CMAKE_PREFIX_PATH).
find_package(PkgConfig QUIET)
if(PKG_CONFIG_FOUND)
  pkg_check_modules(PC_CFITSIO QUIET cfitsio)
endif()
find_path(CFITSIO_INCLUDE_DIR fitsio.h HINTS ${PC_CFITSIO_INCLUDE_DIRS} PATH_SUFFIXES cfitsio)
find_library(CFITSIO_LIBRARY NAMES cfitsio HINTS ${PC_CFITSIO_LIBRARY_DIRS})
if(CFITSIO_INCLUDE_DIR AND EXISTS "${CFITSIO_INCLUDE_DIR}/fitsio.h")
  file(STRINGS "${CFITSIO_INCLUDE_DIR}/fitsio.h" _cfitsio_major REGEX "^#define CFITSIO_MAJOR[ \t]+[0-9]+")
  file(STRINGS "${CFITSIO_INCLUDE_DIR}/fitsio.h" _cfitsio_minor REGEX "^#define CFITSIO_MINOR[ \t]+[0-9]+")
  string(REGEX REPLACE ".*[ \t]([0-9]+).*" "\\1" _cfitsio_major "${_cfitsio_major}")
  string(REGEX REPLACE ".*[ \t]([0-9]+).*" "\\1" _cfitsio_minor "${_cfitsio_minor}")
  if(_cfitsio_major MATCHES "^[0-9]+$" AND _cfitsio_minor MATCHES "^[0-9]+$")
    set(CFITSIO_VERSION "${_cfitsio_major}.${_cfitsio_minor}")
  endif()
  unset(_cfitsio_major)
  unset(_cfitsio_minor)
endif()
include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(CFITSIO
  REQUIRED_VARS CFITSIO_LIBRARY CFITSIO_INCLUDE_DIR
  VERSION_VAR CFITSIO_VERSION
  REASON_FAILURE_MESSAGE
  "fwfs_rt::fits (calibration files, fwfs/calibration_file.hpp) needs cfitsio (fitsio.h, libcfitsio). On Debian/Ubuntu: apt-get install libcfitsio-dev")
if(CFITSIO_FOUND AND NOT TARGET CFITSIO::cfitsio)
  add_library(CFITSIO::cfitsio UNKNOWN IMPORTED)
  set_target_properties(CFITSIO::cfitsio PROPERTIES IMPORTED_LOCATION "${CFITSIO_LIBRARY}"
    INTERFACE_INCLUDE_DIRECTORIES "${CFITSIO_INCLUDE_DIR}")
endif()
mark_as_advanced(CFITSIO_INCLUDE_DIR CFITSIO_LIBRARY)
