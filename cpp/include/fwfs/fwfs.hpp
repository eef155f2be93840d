// fwfs/fwfs.hpp -- the one include for users of the fwfs_rt C++ core.
//
// Data flows one way: pupil + mask catalogue (masks.hpp) -> Sensor (sensor.hpp:
// intensity, derivative, adjoint on preallocated FFTW buffers, fft.hpp) -> image
// geometry and slope maps (geometry.hpp).
#pragma once

#include "fft.hpp"
#include "geometry.hpp"
#include "masks.hpp"
#include "nope.hpp"
#include "pupil.hpp"
#include "sensor.hpp"
