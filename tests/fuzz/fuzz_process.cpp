// libFuzzer target: fwfs_pipeline_process() of the C API on arbitrary frames, under
// ASan + UBSan, for the small pipeline in $FWFS_FUZZ_CALIBRATION (made by
// tests/fuzz/make_corpus.py: an 8 x 8 pyramid, MVM-slopes seed + 2 NOPE iterations,
// background, flat field, bad pixels, saturation and loss-of-lock detection on).
//
// Input: a sequence of frames (N*N float32 values each, raw detector units, any bit
// patterns: NaN, inf, denormals, negative, huge), the last one padded with zeros; at
// most 8 frames per input. When the input's size is not a whole number of frames, its
// first 24 bytes are three doubles handed to fwfs_pipeline_set_controller (gain, leak,
// clip) first: taken only when in range.
//
// The oracle, besides the sanitizers (abort on any breach):
// - every command is finite after every frame (the target: no non-finite command);
// - the status is one of the documented ones; a refused frame (non_finite_frame to
//   non_finite_result) returns the previous commands unchanged;
// - the telemetry ring holds one record per frame (up to its capacity) with that status
//   and finite commands;
// - set_controller refuses values out of range with a message.
// Each input starts from a reset integrator, so that a crash replays from its input.
#include "fwfs_rt.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace {

fwfs_pipeline* g_pipe = nullptr;
std::size_t g_nn = 0, g_na = 0;

[[noreturn]] void breach(const char* what, int status) {
  std::fprintf(stderr, "fuzz_process: %s (status %s)\n", what, fwfs_status_name(status));
  std::abort();
}

bool refused(int s) { return s >= FWFS_NON_FINITE_FRAME && s <= FWFS_NON_FINITE_RESULT; }

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  const char* path = std::getenv("FWFS_FUZZ_CALIBRATION");
  if (!path) {
    std::fprintf(stderr, "fuzz_process: set FWFS_FUZZ_CALIBRATION to a calibration file (tests/fuzz/make_corpus.py)\n");
    std::exit(2);
  }
  g_pipe = fwfs_pipeline_load(path);
  if (!g_pipe) {
    std::fprintf(stderr, "fuzz_process: %s\n", fwfs_last_error());
    std::exit(2);
  }
  g_nn = static_cast<std::size_t>(fwfs_pipeline_frame_size(g_pipe));
  g_na = static_cast<std::size_t>(fwfs_pipeline_actuators(g_pipe));
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::size_t bytes = g_nn * sizeof(float);
  fwfs_telemetry_record rec;
  while (fwfs_pipeline_telemetry_pop(g_pipe, &rec, nullptr, nullptr) == 1) {
  }
  fwfs_pipeline_reset(g_pipe);
  double gain = 0.4, leak = 0, clip = 0;
  if (size % bytes != 0 && size >= 3 * sizeof(double)) {
    double v[3];
    std::memcpy(v, data, sizeof v);
    data += sizeof v, size -= sizeof v;
    const bool in_range = std::isfinite(v[0]) && v[0] >= 0 && v[1] >= 0 && v[1] <= 1 && std::isfinite(v[2]) && v[2] >= 0;
    const int r = fwfs_pipeline_set_controller(g_pipe, v[0], v[1], v[2]);
    if (r != (in_range ? 0 : FWFS_ERROR_ARGUMENT)) breach("set_controller: accepted or refused wrongly", r);
    if (r == 0) gain = v[0], leak = v[1], clip = v[2];
    else if (!*fwfs_last_error()) breach("set_controller refused values without a message", r);
  }
  if (fwfs_pipeline_set_controller(g_pipe, gain, leak, clip) != 0) breach("set_controller refused its own values", -1);
  std::vector<float> frame(g_nn), commands(g_na, 0.0f), before(g_na, 0.0f), popped(g_na);
  int statuses[8], frames = 0;
  for (std::size_t off = 0; off < size && frames < 8; off += bytes, ++frames) {
    std::fill(frame.begin(), frame.end(), 0.0f);
    std::memcpy(frame.data(), data + off, std::min(bytes, size - off));
    before = commands;
    const int s = fwfs_pipeline_process(g_pipe, frame.data(), commands.data());
    if (s < FWFS_OK || s > FWFS_LOCK_RESET) breach("an unknown status", s);
    for (float c : commands)
      if (!std::isfinite(c)) breach("a non-finite command", s);
    if (refused(s) && std::memcmp(before.data(), commands.data(), g_na * sizeof(float)) != 0)
      breach("a refused frame changed the commands", s);
    statuses[frames] = s;
  }
  // the ring keeps the first `capacity` records and drops newer ones while it is full
  const int capacity = fwfs_pipeline_telemetry_capacity(g_pipe);
  int k = 0;
  while (fwfs_pipeline_telemetry_pop(g_pipe, &rec, popped.data(), nullptr) == 1) {
    if (k >= frames || rec.status != statuses[k]) breach("a telemetry record out of order", rec.status);
    for (float c : popped)
      if (!std::isfinite(c)) breach("a non-finite command in the telemetry", rec.status);
    ++k;
  }
  if (k != std::min(frames, capacity)) breach("telemetry records lost", FWFS_OK);
  return 0;
}
