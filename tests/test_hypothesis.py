"""Property-based fuzzing (hypothesis) of the public Python API: whatever the input --
random shapes, dtypes, NaN/inf patterns, zeros, negative and huge counts, saturated
frames, random valid pupils and masks -- a call either raises a ValueError naming the
argument or returns finite output, and an ``out=`` array is untouched on error.

Profiles (``FWFS_RT_HYPOTHESIS_PROFILE``): ``default`` (50 examples per
property, ~1 min for the file), ``long`` (2000 per property, for a soak run:
``FWFS_RT_HYPOTHESIS_PROFILE=long .venv/bin/python -m pytest tests/test_hypothesis.py``).
Deadlines are off: the first call of a shape plans its FFTs.

Magnitudes: phases and perturbations are drawn within +-1e6 rad (a linear operator of a
larger h overflows float32 as mathematics says it must, which is no fault); frames
(detector counts) are drawn over the whole float range, negative, zero and huge
included, because a detector can deliver any of them.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import fwfs_rt  # noqa: E402

settings.register_profile("default", max_examples=50, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile(os.environ.get("FWFS_RT_HYPOTHESIS_PROFILE", "default"))

N, D = 24, 10
SENTINEL = 7.0


@pytest.fixture(scope="module")
def system():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, offset=6), planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=1e-2)
    return dict(pupil=pupil, sensor=sensor, dm=dm, mvm=mvm,
                pcured=fwfs_rt.PCuReD(sensor, dm, taps="derived"),
                nope=fwfs_rt.Nope(sensor, iterations=4),
                pipeline=fwfs_rt.Pipeline(sensor, dm, iterations=2),
                flat=sensor.intensity(np.zeros((N, N))))


DTYPES = st.sampled_from([np.float64, np.float32, np.float16, np.int32, np.uint8, np.int64,
                          np.complex128, np.bool_])
REAL_FLOATS = st.sampled_from([np.float64, np.float32])


def arrays(shape, dtype, elements):
    return hnp.arrays(dtype, shape, elements=elements, fill=elements)


@st.composite
def any_array(draw, shape, magnitude):
    """An array that is right or wrong in one or more ways: shape, dtype, layout, values
    (NaN/inf sprinkled, zeros, negatives, up to `magnitude`)."""
    shape = draw(st.one_of(st.just(shape), hnp.array_shapes(min_dims=0, max_dims=3, max_side=N + 2)))
    dtype = draw(st.one_of(REAL_FLOATS, DTYPES))
    if np.dtype(dtype).kind == "f":
        finfo = np.finfo(dtype)
        hi = float(np.asarray(min(magnitude, float(finfo.max)), dtype))   # representable in dtype
        el = st.floats(-hi, hi, allow_nan=False, allow_infinity=False, width=finfo.bits)
    elif np.dtype(dtype).kind == "c":
        el = st.complex_numbers(max_magnitude=1e3, allow_nan=False, allow_infinity=False)
    elif np.dtype(dtype).kind == "b":
        el = st.booleans()
    else:
        info = np.iinfo(dtype)
        el = st.integers(int(info.min), int(info.max))
    a = draw(arrays(shape, dtype, el))
    if a.size and np.dtype(dtype).kind == "f" and draw(st.booleans()):
        k = draw(st.integers(1, min(a.size, 8)))
        idx = draw(st.lists(st.integers(0, a.size - 1), min_size=k, max_size=k))
        a.reshape(-1)[idx] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    if a.ndim >= 1 and a.shape[-1] > 1 and draw(st.booleans()):
        a = np.repeat(a, 2, axis=-1)[..., ::2]           # same values, non-contiguous
    return a


@st.composite
def frames(draw):
    """Detector frames: the flat model frame times a random flux (zero, negative, huge
    included), with noise, saturation (clipped at a level), NaN/inf pixels and dead
    regions -- always of the right shape (the shape errors are fuzzed elsewhere)."""
    base = draw(st.sampled_from(["flat", "random", "zeros", "constant"]))
    flux = draw(st.one_of(st.sampled_from([0.0, -1.0, 1.0, 1e-30, 1e30, 3e38]),
                          st.floats(-1e6, 1e6, allow_nan=False)))
    seed = draw(st.integers(0, 2 ** 16))
    rng = np.random.default_rng(seed)
    if base == "flat":
        f = np.ones((N, N)) * (1.0 / N ** 2)
    elif base == "random":
        f = rng.random((N, N))
    elif base == "zeros":
        f = np.zeros((N, N))
    else:
        f = np.full((N, N), 1.0)
    f = f * flux
    if draw(st.booleans()):          # saturation at a random level
        f = np.minimum(f, draw(st.floats(0, 1e6, allow_nan=False)))
    if draw(st.booleans()):          # dead rows
        f[rng.integers(0, N, 3)] = 0.0
    if draw(st.booleans()):
        k = draw(st.integers(1, 10))
        f.reshape(-1)[rng.integers(0, N * N, k)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    dtype = draw(REAL_FLOATS)
    with np.errstate(over="ignore"):
        return f.astype(dtype)


def named(err, *names):
    """A ValueError message that starts by naming one of `names`."""
    head = str(err).split(":")[0]
    return any(n in head for n in names)


# ---- sensor operators ------------------------------------------------------------------
@given(data=st.data(), method=st.sampled_from(["intensity", "derivative", "adjoint", "slopes"]))
def test_sensor_operators(system, data, method):
    s = system["sensor"]
    phi = data.draw(any_array((N, N), 1e6), label="phi")
    second = data.draw(any_array((N, N), 1e6 if method == "derivative" else 1e30), label="second")
    use_out = data.draw(st.booleans())
    out = np.full((N, N), SENTINEL, s.dtype)
    try:
        if method == "intensity":
            got = s.intensity(phi, out=out if use_out else None)
        elif method == "derivative":
            got = s.derivative(phi, h=second, out=out if use_out else None)
        elif method == "adjoint":
            got = s.adjoint(phi, r=second, out=out if use_out else None)
        else:
            got = s.slopes(second)
    except ValueError as e:
        assert named(e, "phi", "h", "r", "frame", "out"), e
        assert (out == SENTINEL).all(), "out written on error"
        return
    for g in (got if isinstance(got, tuple) else (got,)):
        assert np.isfinite(g).all()
    if use_out and method != "slopes":
        assert got is out


# ---- reconstructors ----------------------------------------------------------------------
@given(frame=st.one_of(frames(), any_array((N, N), 3e38)))
def test_nope(system, frame):
    nope = system["nope"]
    out = np.full((N, N), SENTINEL, system["sensor"].dtype)
    try:
        res = nope.reconstruct(frame, out=out)
    except ValueError as e:
        assert named(e, "frame", "phi0", "out"), e
        assert (out == SENTINEL).all()
        return
    assert np.isfinite(res.phase).all()
    assert res.status in ("completed", "zero_step", "non_finite_step", "non_finite_frame", "discrepancy")
    if res.status == "non_finite_frame":
        assert not np.isfinite(frame).all()


@given(frame=st.one_of(frames(), any_array((N, N), 3e38)), which=st.sampled_from(["mvm", "pcured"]))
def test_linear_reconstructors(system, frame, which):
    rec = system[which]
    try:
        c = rec.reconstruct(frame)
    except ValueError as e:
        assert named(e, "frame"), e
        return
    assert c.shape == (system["dm"].actuators,) and np.isfinite(c).all()


@given(frame=st.one_of(frames(), any_array((N, N), 3e38)))
def test_pipeline(system, frame):
    p = system["pipeline"]
    p.reset()
    p.process(system["flat"] * 1.2)                  # some state to keep
    before = p.commands.copy()
    out = np.full(p.actuators, SENTINEL, p.dtype)
    try:
        res = p.process(frame, out=out)
    except ValueError as e:
        assert named(e, "frame", "out"), e
        assert (out == SENTINEL).all()
        np.testing.assert_array_equal(p.commands, before)
        return
    assert np.isfinite(p.commands).all() and np.isfinite(out).all()
    if res.refused:        # a refused frame changes no state
        np.testing.assert_array_equal(p.commands, before)


# ---- constructors: counts, parameters, pupils, masks -------------------------------------------
COUNTS = st.one_of(st.integers(-3, 50), st.sampled_from([10 ** 6, 10 ** 9, 2 ** 31, 2 ** 63]),
                   st.floats(allow_nan=True), st.none(), st.booleans())


@given(iterations=COUNTS, alpha=st.one_of(st.floats(allow_nan=True), st.integers(-5, 50)))
def test_nope_parameters(system, iterations, alpha):
    try:
        n = fwfs_rt.Nope(system["sensor"], iterations=iterations, alpha=alpha)
    except ValueError as e:
        assert named(e, "iterations", "alpha"), e
        return
    res = n.reconstruct(system["flat"])
    assert np.isfinite(res.phase).all()


@given(n=st.one_of(st.integers(-4, 40), st.floats(allow_nan=True)), d=st.floats(allow_nan=True, allow_infinity=True),
       obstruction=st.floats(allow_nan=True, allow_infinity=True))
def test_disc_pupil(n, d, obstruction):
    try:
        p = fwfs_rt.disc_pupil(n, d, obstruction)
    except ValueError as e:
        assert named(e, "N", "n", "D", "d", "obstruction"), e
        return
    assert p.shape == (n, n) and set(np.unique(p)) <= {0.0, 1.0}


MASKS = {   # catalogue masks with parameters scaled to the grid (offsets ~N/4)
    "pyramid": lambda n, d, m: fwfs_rt.masks.pyramid(n, n / 4, modulation=m, D=d),
    "flattened_pyramid": lambda n, d, m: fwfs_rt.masks.flattened_pyramid(n, d / 4, modulation=m, D=d),
    "x_roof": lambda n, d, m: fwfs_rt.masks.x_roof(n, n / 4, modulation=m, D=d),
    "two_roofs": lambda n, d, m: fwfs_rt.masks.two_roofs(n, n / 4, modulation=m, D=d),
    "cone": lambda n, d, m: fwfs_rt.masks.cone(n, n / 4, modulation=m, D=d),
    "zernike": lambda n, d, m: fwfs_rt.masks.zernike(n, d, modulation=m),
    "iquad": lambda n, d, m: fwfs_rt.masks.iquad(n, modulation=m, D=d),
    "bio_edge": lambda n, d, m: fwfs_rt.masks.bio_edge(n, d, n / 4, modulation=m),
}


@given(name=st.sampled_from(sorted(MASKS)), n=st.integers(8, 40), frac=st.floats(0.1, 1.0),
       obstruction=st.floats(0.0, 0.6), modulation=st.one_of(st.just(0.0), st.floats(-2, 4)),
       phase_seed=st.integers(0, 1000))
def test_random_valid_pupils_and_masks(name, n, frac, obstruction, modulation, phase_seed):
    """A sensor from a random pupil and catalogue mask either refuses with a message
    naming the argument or gives finite frames and derivatives for a random phase."""
    d = max(1.0, frac * n)
    try:
        pupil = fwfs_rt.disc_pupil(n, d, obstruction)
        ms = MASKS[name](n, d, modulation)
        s = fwfs_rt.Sensor(pupil, ms, planner="estimate")
    except ValueError as e:
        assert str(e).split(":")[0].strip(), e            # names what it refuses
        return
    phi = np.random.default_rng(phase_seed).normal(size=(n, n)) * pupil
    assert np.isfinite(s.intensity(phi)).all()
    assert np.isfinite(s.derivative(phi, h=pupil)).all()
