"""An `out=` that shares memory with an input is refused, before any work, with a
ValueError naming both arguments: in the Python API (np.may_share_memory) and in direct
calls of the extension (the bindings' pointer-range test, cpp/src/bindings.cpp
``separate``), and the output is left unwritten."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core

N, D = 32, 8


@pytest.fixture(scope="module")
def parts():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    return pupil, sensor, dm


def refused(call, out_name, in_name, *watched):
    """The call raises a ValueError naming both arguments and writes none of `watched`
    (the shared buffers: the refusal comes before any work)."""
    before = [np.array(w, copy=True) for w in watched]
    with pytest.raises(ValueError) as e:
        call()
    for w, b in zip(watched, before):
        np.testing.assert_array_equal(w, b)
    msg = str(e.value)
    assert msg.startswith(f"{out_name}: shares memory with {in_name}"), msg
    assert f"({out_name} aliases {in_name})" in msg, msg


def test_python_api_refuses_aliased_outputs(parts):
    pupil, sensor, dm = parts
    rng = np.random.default_rng(0)
    phi = 0.1 * rng.normal(size=(N, N))
    keep = phi.copy()
    refused(lambda: sensor.intensity(phi, out=phi), "out", "phi")
    refused(lambda: sensor.derivative(phi, keep.copy(), out=phi), "out", "phi")
    h = keep.copy()
    refused(lambda: sensor.derivative(phi, h, out=h), "out", "h")
    r = keep.copy()
    refused(lambda: sensor.adjoint(phi, r, out=r), "out", "r")
    np.testing.assert_array_equal(phi, keep)                  # nothing was written
    frame = sensor.intensity(phi)
    sx = np.zeros((D, D))
    refused(lambda: sensor.slopes(frame, out=(sx, sx)), "out[1]", "out[0]")
    big = np.zeros((2, N, N))                                 # a view into one buffer is an alias too
    refused(lambda: sensor.intensity(big[0], out=big[0]), "out", "phi")
    c = np.zeros(dm.actuators)
    buf = np.zeros(N * N)
    refused(lambda: dm.phase(buf[:dm.actuators], out=buf.reshape(N, N)), "out", "commands")
    nope = fwfs_rt.Nope(sensor, iterations=2)
    f = frame.copy()
    refused(lambda: nope.reconstruct(f, out=f), "out", "frame")
    p0 = np.zeros((N, N))
    refused(lambda: nope.reconstruct(frame, phi0=p0, out=p0), "out", "phi0")
    # separate arrays are fine
    out = np.empty((N, N))
    assert sensor.intensity(phi, out=out) is out and dm.phase(c, out=np.empty((N, N))).shape == (N, N)


def test_pipeline_process_refuses_an_aliased_output(parts):
    pupil, sensor, dm = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, iterations=0, dtype="float64")
    buf = np.zeros(N * N)
    buf[:] = sensor.intensity(np.zeros((N, N))).ravel()
    refused(lambda: pipe.process(buf.reshape(N, N), out=buf[:pipe.actuators]), "out", "frame", buf)


def test_bindings_refuse_aliased_outputs(parts):
    pupil, sensor, dm = parts
    s = sensor._core
    phi = np.random.default_rng(0).normal(size=(N, N))
    refused(lambda: s.intensity(phi, phi), "out", "phi", phi)
    refused(lambda: s.derivative(phi, np.zeros((N, N)), phi), "out", "phi")
    h = np.zeros((N, N))
    refused(lambda: s.derivative(phi, h, h), "out", "h")
    r = np.zeros((N, N))
    refused(lambda: s.adjoint(phi, r, r), "out", "r")
    m = dm._core
    buf = np.zeros(N * N)
    buf[:] = np.arange(N * N) * 1e-3
    refused(lambda: m.phase(buf[:dm.actuators], buf.reshape(N, N)), "out", "commands", buf)
    refused(lambda: m.fit(buf.reshape(N, N), buf[:dm.actuators]), "out", "phase", buf)
    mvm = _core.MVMF64(N, "full-frame", None)
    frame = np.ones((N, N))
    refused(lambda: mvm.signal(frame, frame.reshape(-1)), "out", "frame")
    # overlapping only partly (the last bytes of one, the first of the other) is an alias
    both = np.zeros(2 * N * N)
    a, b = both[:N * N].reshape(N, N), both[N * N - 1:2 * N * N - 1].reshape(N, N)
    both[:] = 1.0
    refused(lambda: s.intensity(a, b), "out", "phi", both)
    # adjacent, not overlapping: accepted
    s.intensity(both[:N * N].reshape(N, N), both[N * N:].reshape(N, N))
