// fwfs/fwfs.hpp -- the one include for users of the fwfs_rt C++ core.
//
// Data flows one way: pupil + mask catalogue (masks.hpp) -> Sensor (sensor.hpp:
// intensity, derivative, adjoint on preallocated FFTW buffers, fft.hpp) -> image
// geometry and slope maps (geometry.hpp) -> reconstructors: the matrix-vector product
// (mvm.hpp), PCuReD (pcured.hpp) and NOPE (nope.hpp) over a forward model (the sensor
// itself, or the command-space model of command_model.hpp) -> the Fried mirror's
// commands (mirror.hpp). pipeline.hpp chains them, from a raw frame to integrated
// commands, as a real-time controller embeds it.
#pragma once

#include "command_model.hpp"
#include "command_prior.hpp"
#include "commands_fit.hpp"
#include "fine_model.hpp"
#include "fft.hpp"
#include "geometry.hpp"
#include "masks.hpp"
#include "mirror.hpp"
#include "mvm.hpp"
#include "nope.hpp"
#include "pcured.hpp"
#include "pipeline.hpp"
#include "pool.hpp"
#include "pupil.hpp"
#include "sensor.hpp"
#include "subpixel_model.hpp"
#include "supernodal.hpp"
#include "telemetry.hpp"
