// libFuzzer target: fwfs_pipeline_load() (the C API, cpp/src/c_api.cpp, and the FITS
// reader of fwfs/calibration_file.hpp) on arbitrary bytes, under ASan + UBSan.
//
// Input: one mode byte, then the bytes of a file. With bit 0 of the mode byte set, the
// target first recomputes the CHECKSUM/DATASUM of every HDU it can read (with cfitsio),
// so that mutations get past the checksum test and reach the keywords, the shapes and
// the array values; with it clear the bytes are loaded as they are (the checksum test
// itself, truncations, headers that are not FITS).
//
// The oracle, besides the sanitizers: a load that fails leaves a message naming the file
// (fwfs_last_error); a load that succeeds gives a pipeline whose sizes are positive and
// which turns a frame of the model's flux and a frame of NaN into finite commands with a
// valid status (a file that loads is a calibration the loop can run). Any breach calls
// abort(), which libFuzzer reports as a crash with the input saved.
#include "fwfs_rt.h"

#include <fitsio.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

namespace {

std::string g_path;

[[noreturn]] void breach(const char* what, const char* detail) {
  std::fprintf(stderr, "fuzz_calibration: %s: %s\n", what, detail);
  std::abort();
}

bool write_file(const std::string& path, const std::uint8_t* data, std::size_t size) {
  FILE* f = std::fopen(path.c_str(), "wb");
  if (!f) return false;
  const bool ok = std::fwrite(data, 1, size, f) == size;
  return std::fclose(f) == 0 && ok;
}

// Recomputes the checksums of every HDU cfitsio can reach; stops at the first one it
// cannot (the loader then refuses the file there). The file's size is not changed when
// it is a whole number of FITS records (cfitsio rewrites two header cards in place).
void reseal(const std::string& path) {
  fitsfile* f = nullptr;
  int st = 0;
  if (fits_open_diskfile(&f, path.c_str(), READWRITE, &st)) {
    fits_clear_errmsg();
    return;
  }
  int n = 0;
  if (!fits_get_num_hdus(f, &n, &st))
    for (int k = 1; k <= n && st == 0; ++k) {
      int type = 0;
      if (fits_movabs_hdu(f, k, &type, &st)) break;
      fits_write_chksum(f, &st);
    }
  st = 0;
  fits_close_file(f, &st);
  fits_clear_errmsg();
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  const char* dir = std::getenv("TMPDIR");
  g_path = std::string(dir && *dir ? dir : "/tmp") + "/fwfs_fuzz_calibration_" + std::to_string(getpid()) + ".fits";
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1) return 0;
  if (!write_file(g_path, data + 1, size - 1)) breach("cannot write the input file", g_path.c_str());
  if (data[0] & 1) reseal(g_path);
  fwfs_pipeline* p = fwfs_pipeline_load(g_path.c_str());
  if (!p) {
    const char* msg = fwfs_last_error();
    if (!msg || !std::strstr(msg, "fwfs_pipeline_load: ") || !std::strstr(msg, g_path.c_str()))
      breach("a refused file without a message naming it", msg ? msg : "(null)");
    std::remove(g_path.c_str());
    return 0;
  }
  std::remove(g_path.c_str());
  const int nn = fwfs_pipeline_frame_size(p), na = fwfs_pipeline_actuators(p);
  if (nn < 4 || na < 1) breach("a loaded pipeline with sizes out of range", fwfs_last_error());
  std::vector<float> frame(static_cast<std::size_t>(nn), 1.0f), commands(static_cast<std::size_t>(na), 0.0f);
  for (int k = 0; k < 2; ++k) {
    if (k == 1) std::fill(frame.begin(), frame.end(), std::numeric_limits<float>::quiet_NaN());
    const int s = fwfs_pipeline_process(p, frame.data(), commands.data());
    if (s < FWFS_OK || s > FWFS_LOCK_RESET) breach("process returned an unknown status", fwfs_status_name(s));
    for (float c : commands)
      if (!std::isfinite(c)) breach("a loaded pipeline wrote a non-finite command", fwfs_status_name(s));
  }
  fwfs_telemetry_record rec;
  while (fwfs_pipeline_telemetry_pop(p, &rec, nullptr, nullptr) == 1) {
  }
  fwfs_pipeline_free(p);
  return 0;
}
