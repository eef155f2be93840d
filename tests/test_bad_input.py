"""Bad input raises ValueError naming the argument and the expected form, and nothing is
written to a caller's out= array when a call fails."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import masks

from conftest import CATALOGUE, D, N


@pytest.fixture(scope="module")
def sensor(pupil):
    return fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", planner="estimate")


@pytest.mark.parametrize("args, match", [
    ((1, 1), "N"), ((2.5, 1), "N"), (("64", 16), "N"), ((64, 0), "D"), ((64, 65), "D"),
    ((64, float("nan")), "D"), ((64, 16, 1.0), "obstruction"), ((64, 16, -0.1), "obstruction"),
])
def test_disc_pupil_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        fwfs_rt.disc_pupil(*args)


@pytest.mark.parametrize("call, match", [
    (lambda: masks.pyramid(1, 4), "N"),
    (lambda: masks.pyramid(64, -3), "offset"),
    (lambda: masks.pyramid(64, float("inf")), "offset"),
    (lambda: masks.pyramid(64, 16, modulation=2.0), "D"),
    (lambda: masks.pyramid(64, 16, modulation=-1.0, D=16), "modulation"),
    (lambda: masks.pyramid(64, 16, modulation=2.0, modulation_points=0, D=16), "modulation_points"),
    (lambda: masks.n_sided_pyramid(64, 1, 10), "sides"),
    (lambda: masks.zernike(64, 20), "4\\*D"),
    (lambda: masks.bio_edge(64, 16, 16, -1.0), "width"),
    (lambda: masks.bio_edge_grey(64, 16, 16, 0.0), "width"),
    (lambda: masks.deep_pyramid(64, 16, np.zeros((32, 32))), "d"),
    (lambda: masks.deep_pyramid(64, 16, np.full((64, 64), np.nan)), "d"),
    (lambda: masks.custom([np.ones((8, 8)), np.ones((9, 9))]), "channel 1"),
    (lambda: masks.custom([np.ones((8, 8))], weights=[1, 2]), "weights"),
    (lambda: masks.custom([np.full((8, 8), np.inf)]), "finite"),
    (lambda: masks.custom([]), "masks"),
])
def test_mask_factories_bad_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_sensor_constructor_bad_arguments(pupil):
    ms = CATALOGUE["pyramid"]
    with pytest.raises(ValueError, match="pupil"):
        fwfs_rt.Sensor(np.ones((N, N + 1)), ms)
    with pytest.raises(ValueError, match="pupil"):
        fwfs_rt.Sensor(np.where(pupil > 0, np.nan, 0.0), ms)
    with pytest.raises(ValueError, match="pupil"):
        fwfs_rt.Sensor(np.zeros((N, N)), ms)
    with pytest.raises(ValueError, match="pupil"):
        fwfs_rt.Sensor(pupil.astype(complex), ms)
    with pytest.raises(ValueError, match="masks"):
        fwfs_rt.Sensor(fwfs_rt.disc_pupil(2 * N, D), ms)
    with pytest.raises(ValueError, match="masks"):
        fwfs_rt.Sensor(pupil, np.ones((N, N // 2)))
    with pytest.raises(ValueError, match="weights"):
        fwfs_rt.Sensor(pupil, ms, weights=[1.0])
    with pytest.raises(ValueError, match="dtype"):
        fwfs_rt.Sensor(pupil, ms, dtype="int8")
    with pytest.raises(ValueError, match="threads"):
        fwfs_rt.Sensor(pupil, ms, threads=0)
    with pytest.raises(ValueError, match="planner"):
        fwfs_rt.Sensor(pupil, ms, planner="fast")
    with pytest.raises(ValueError, match="pixel_weights"):
        fwfs_rt.Sensor(pupil, ms, pixel_weights=-np.ones((N, N)))
    with pytest.raises(ValueError, match="pixel_weights"):
        fwfs_rt.Sensor(pupil, ms, pixel_weights=np.ones((N, 3)))


def test_sensor_accepts_arrays_with_weights(pupil):
    # estimate plans: a measuring planner times its candidate plans per sensor, so two
    # sensors of the same operator may sum in another order (measured 5e-16 relative);
    # with the same plans the two must agree bit for bit
    s = fwfs_rt.Sensor(pupil, np.stack(CATALOGUE["two_roofs"].masks), weights=[0.5, 0.5],
                       dtype="float64", planner="estimate")
    ref = fwfs_rt.Sensor(pupil, CATALOGUE["two_roofs"], dtype="float64", planner="estimate")
    phi = np.zeros_like(pupil)
    assert np.array_equal(s.intensity(phi), ref.intensity(phi))


@pytest.mark.parametrize("bad, match", [
    (np.zeros((N, N - 1)), "phi: expected shape"),
    (np.zeros((N, N), complex), "phi: expected a real"),
    (np.full((N, N), np.nan), "phi: must be finite"),
    (np.full((N, N), np.inf), "phi: must be finite"),
    (np.zeros((N, N), bool), "phi: expected a real"),
    ("flat", "phi"),
])
def test_operator_bad_phase_leaves_out_untouched(sensor, bad, match):
    out = np.full((N, N), 7.0, np.float32)
    for call in (lambda: sensor.intensity(bad, out=out),
                 lambda: sensor.derivative(bad, np.zeros((N, N)), out=out),
                 lambda: sensor.adjoint(bad, np.zeros((N, N)), out=out)):
        with pytest.raises(ValueError, match=match):
            call()
        assert np.all(out == 7.0)


def test_operator_bad_direction_and_out(sensor):
    phi = np.zeros((N, N), np.float32)
    out = np.full((N, N), 7.0, np.float32)
    with pytest.raises(ValueError, match="h: must be finite"):
        sensor.derivative(phi, np.full((N, N), np.nan), out=out)
    with pytest.raises(ValueError, match="r: expected shape"):
        sensor.adjoint(phi, np.zeros(N * N), out=out)
    assert np.all(out == 7.0)
    with pytest.raises(ValueError, match="out: expected shape"):
        sensor.intensity(phi, out=np.zeros((N, N), np.float64))
    with pytest.raises(ValueError, match="out: expected shape"):
        sensor.intensity(phi, out=np.zeros((N, N + 1), np.float32))
    with pytest.raises(ValueError, match="out: expected a writable C-contiguous"):
        sensor.intensity(phi, out=np.zeros((N, 2 * N), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="out: expected a numpy"):
        sensor.intensity(phi, out=[0.0] * (N * N))
    with pytest.raises(ValueError, match="frame"):
        sensor.slopes(np.full((N, N), np.nan))


def test_other_real_dtypes_are_converted(sensor):
    phi64 = np.zeros((N, N))
    assert np.array_equal(sensor.intensity(phi64), sensor.intensity(phi64.astype(np.float32)))
    assert np.array_equal(sensor.intensity(np.zeros((N, N), int)), sensor.intensity(phi64))


def test_core_classes_check_shapes_when_called_directly(pupil):
    # the private bindings must refuse what would otherwise read out of bounds
    core = fwfs_rt._core.SensorF64(pupil, CATALOGUE["pyramid"].fft_order(), [1.0])
    with pytest.raises(ValueError, match="phi"):
        core.intensity(np.zeros((N // 2, N)), np.zeros((N, N)))
    with pytest.raises(ValueError, match="masks"):
        fwfs_rt._core.SensorF64(pupil, [np.ones((N // 2, N // 2), complex)], [1.0])
