"""A frame split over threads (``Pipeline(threads=2)``, fwfs/pool.hpp): the same commands
as one thread to rounding, the options checked by name, kept across a reconfiguration
and out of the calibration. The bitwise checks (threaded == serial, a refused frame
keeps every state) and the allocation count are in tests/cpp/test_core.cpp."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core

N, D = 48, 12


@pytest.fixture(scope="module")
def model():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float32", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil, dtype="float32")
    rng = np.random.default_rng(3)
    frames = [np.ascontiguousarray(sensor.intensity(dm.phase(0.3 * rng.normal(size=dm.actuators))), np.float32)
              for _ in range(6)]
    return sensor, dm, frames


def _commands(pipe, frames):
    out = np.empty(pipe.actuators, np.float32)
    seq = []
    for f in frames:
        assert pipe._core.process(f, out) == "ok"
        seq.append(out.copy())
    return np.array(seq)


@pytest.mark.parametrize("seed, bad", [("mvm", False), ("pcured", False), ("mvm", True)])
def test_two_threads_give_the_commands_of_one(model, seed, bad):
    """Six integrated frames, 3 NOPE iterations. The two pipelines run other FFT plans
    (two threads always use row and column passes, one thread may use FFTW's 2-D plan),
    so they differ by the transforms' rounding, a few float32 eps per transform, carried
    through a contracting iteration, the fit and the integrator: the bound 1e3 eps of the
    largest command (1.2e-4 relative) is far above that (~1e-6 seen) and far below any
    wrong split of a pass (a share left undone or done twice moves the commands by O(1)).
    With bad pixels (every tenth pixel: weight 0 in NOPE's norms) the two paths of the
    weighted sums are both taken: one thread sums the step's denominator in the backward
    transform's last pass, two in a pass of its own; a path that drops the weights
    changes the step by the bad pixels' share of ||I' g||^2 (~10 %)."""
    sensor, dm, frames = model
    seeded = fwfs_rt.PCuReD(sensor, dm, domains=1, training=4) if seed == "pcured" else seed
    kw = dict(bad_pixels=(np.arange(N * N) % 10 == 3).reshape(N, N)) if bad else {}
    one = fwfs_rt.Pipeline(sensor, dm, seed=seeded, iterations=3, **kw)
    two = fwfs_rt.Pipeline(sensor, dm, seed=seeded, iterations=3, threads=2, **kw)
    assert (one.threads, two.threads) == (1, 2)
    c1, c2 = _commands(one, frames), _commands(two, frames)
    scale = np.abs(c1).max()
    assert scale > 0
    assert np.abs(c2 - c1).max() <= 1e3 * np.finfo(np.float32).eps * scale


def test_threads_and_pin_are_checked_by_name(model):
    sensor, dm, _ = model
    for bad in (0, -1, _core.MAX_POOL_THREADS + 1, 1.5, "2"):
        with pytest.raises(ValueError, match="^threads"):
            fwfs_rt.Pipeline(sensor, dm, threads=bad)
    with pytest.raises(ValueError, match="^pin: expected threads - 1 = 1"):
        fwfs_rt.Pipeline(sensor, dm, threads=2, pin=[0, 1])
    with pytest.raises(ValueError, match="^pin"):
        fwfs_rt.Pipeline(sensor, dm, threads=2, pin=[-1])
    with pytest.raises(ValueError, match="^pin"):
        fwfs_rt.Pipeline(sensor, dm, threads=2, pin="0")


def test_pinned_worker(model):
    """A worker pinned to a CPU this process may use (the pool pins with
    pthread_setaffinity_np at construction); one it may not use is refused by name."""
    import os

    sensor, dm, frames = model
    cpus = sorted(os.sched_getaffinity(0))
    pipe = fwfs_rt.Pipeline(sensor, dm, threads=2, pin=[cpus[-1]])
    assert pipe.pin == [cpus[-1]]
    _commands(pipe, frames[:2])
    with pytest.raises(ValueError, match="^pin: cannot pin"):
        fwfs_rt.Pipeline(sensor, dm, threads=2, pin=[_core.MAX_POOL_THREADS * 16 - 1])


def test_threads_survive_reconfigure_and_stay_out_of_the_calibration(model):
    sensor, dm, frames = model
    pipe = fwfs_rt.Pipeline(sensor, dm, iterations=2, threads=2)
    assert "threads" not in pipe.calibration["options"] and "pool" not in pipe.calibration
    assert pipe.reconfigure(iterations=3)
    _commands(pipe, frames[:1])          # the loop takes the new calibration here
    assert not pipe._core.pending and pipe.threads == 2
    again = fwfs_rt.Pipeline.from_calibration(pipe.calibration, threads=2)
    assert again.threads == 2
