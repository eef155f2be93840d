"""The reconstructors' common interface (fwfs_rt.reconstructors.base.Reconstructor):
frame in, commands out, ``phase``, ``reset``, per-call status and timings, and
``save``/``load`` round trips that give the same commands bit for bit, for every
reconstructor; files of another kind, version, grid or mirror are refused by name."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.reconstructors import MVM, NopeReconstructor, OversampledNope, PCuReD, Reconstructor
from fwfs_rt.sim.atmosphere import von_karman_phase

N, D = 32, 8


def pyramid(n, d):
    return fwfs_rt.masks.pyramid(n, n // 4)


@pytest.fixture(scope="module")
def parts():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, pyramid(N, D), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = MVM(sensor, dm)
    training = np.stack([von_karman_phase(N, D, rms=0.1, seed=s) for s in range(6)])
    made = {
        "mvm": mvm,
        "mvm-slopes": MVM(sensor, dm, signal="slopes", regularisation=3e-2),
        "pcured": PCuReD(sensor, dm, training=training, domains=2),
        "pcured-derived": PCuReD(sensor, dm, taps="derived", training=training, photons=None),
        "pcured-rows": PCuReD(sensor, dm, preprocessing="row-global", training=200, domains=2),
        "nope": NopeReconstructor(mvm, iterations=3, prior=0.3,
                                  bands=fwfs_rt.nope.radial_bands(N, D, [3.0], [1.0, 0.5])),
        "oversampled": OversampledNope(mvm, pyramid, m=2, iterations=3, prior=0.1),
    }
    frame = sensor.intensity(0.4 * von_karman_phase(N, D, rms=1.0, seed=9) * (pupil > 0))
    return sensor, dm, made, frame


@pytest.mark.parametrize("name", ["mvm", "mvm-slopes", "pcured", "pcured-derived", "pcured-rows", "nope",
                                  "oversampled"])
def test_interface_and_save_load_round_trip(parts, name, tmp_path):
    sensor, dm, made, frame = parts
    rec = made[name]
    assert isinstance(rec, Reconstructor) and rec.actuators == dm.actuators
    c = rec.reconstruct(frame)
    assert c.shape == (dm.actuators,) and np.all(np.isfinite(c)) and np.any(c != 0)
    assert rec.last_status in ("ok", "completed") and set(rec.last_timings) == set(rec.PARTS)
    np.testing.assert_array_equal(rec.phase(frame), dm.phase(c.astype(np.float64)))
    rec.reset()
    path = tmp_path / f"{name}.npz"
    rec.save(path)
    again = type(rec).load(path, sensor, dm)
    np.testing.assert_array_equal(again.reconstruct(frame), c)
    assert repr(again) == repr(rec)


def test_load_refuses_what_it_cannot_use(parts, tmp_path):
    sensor, dm, made, _ = parts
    path = tmp_path / "mvm.npz"
    made["mvm"].save(path)
    with pytest.raises(ValueError, match="holds a 'mvm' reconstructor, expected 'pcured'"):
        PCuReD.load(path, sensor, dm)
    with pytest.raises(ValueError, match="actuators"):
        MVM.load(path, sensor, fwfs_rt.FriedDM(D // 2, sensor.pupil))
    z = dict(np.load(path))
    z["format_version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **z)
    with pytest.raises(ValueError, match="format version 99"):
        MVM.load(tmp_path / "future.npz", sensor, dm)
    (tmp_path / "junk.npz").write_bytes(b"not a file of arrays")
    with pytest.raises(ValueError, match="path: cannot read"):
        MVM.load(tmp_path / "junk.npz", sensor, dm)
    with pytest.raises(ValueError, match="path: cannot read"):
        MVM.load(tmp_path / "missing.npz", sensor, dm)


def test_pcured_training_argument(parts):
    sensor, dm, made, frame = parts
    with pytest.raises(ValueError, match="training"):
        PCuReD(sensor, dm, training=np.zeros((N, N)))              # one phase without the count axis
    with pytest.raises(ValueError, match=r"training\[0\]"):
        PCuReD(sensor, dm, training=np.full((2, N, N), np.nan))
    # noise-free, the same phases give the same taps whether drawn here (seeds from the
    # generator of `seed`) or passed in
    drawn = PCuReD(sensor, dm, training=3, photons=None, seed=5)
    rng = np.random.default_rng(5)
    phases = np.stack([von_karman_phase(N, D, rms=0.1, seed=int(rng.integers(1 << 31))) for _ in range(3)])
    passed = PCuReD(sensor, dm, training=phases, photons=None)
    np.testing.assert_array_equal(drawn.taps_x, passed.taps_x)
    np.testing.assert_array_equal(drawn.taps_y, passed.taps_y)


def test_calibration_from_measured_frames(parts):
    """The MVM calibrates on any source of frames (the instrument, as real systems do):
    with the model as that source it is the model-calibrated MVM bit for bit; from
    push-pull frames measured beforehand the same; from another optics (here the same
    pyramid with its images 1 pixel further out) a different, working reconstructor."""
    sensor, dm, made, frame = parts
    model = made["mvm"]
    via = MVM(sensor, dm, measure=lambda c: sensor.intensity(dm.phase(c)))
    np.testing.assert_array_equal(via.R, model.R)
    a = model.amplitude
    plus, minus = [], []
    for j in range(dm.actuators):
        c = np.zeros(dm.actuators)
        c[j] = a
        plus.append(sensor.intensity(dm.phase(c)))
        minus.append(sensor.intensity(dm.phase(-c)))
    flat = sensor.intensity(np.zeros((N, N)))
    arrays = MVM.from_frames(sensor, dm, np.stack(plus), np.stack(minus), flat, a)
    np.testing.assert_array_equal(arrays.R, model.R)
    assert model.calibrated_on == "model" and arrays.calibrated_on == "measured"
    other = fwfs_rt.Sensor(sensor.pupil, fwfs_rt.masks.pyramid(N, N // 4 + 1), dtype="float64")
    real = MVM(sensor, dm, measure=lambda c: other.intensity(dm.phase(c)))
    assert real.calibrated_on == "measured" and not np.allclose(real.R, model.R)
    on = sensor.pupil > 0
    c_true = dm.fit(von_karman_phase(N, D, rms=0.1, seed=4) * on)
    seen = other.intensity(dm.phase(c_true))

    def error(rec):
        d = dm.phase(rec.reconstruct(seen).astype(np.float64) - c_true)[on]
        return np.std(d) / np.std(dm.phase(c_true)[on])
    # the MVM calibrated on the optics that made the frame beats the one calibrated on a
    # model of them (measured 0.018 against 2.6: a 1-pixel image shift defeats the model)
    assert error(real) < 0.05 and error(real) < 0.3 * error(model), (error(real), error(model))
    with pytest.raises(ValueError, match="plus, minus"):
        MVM.from_frames(sensor, dm, np.stack(plus)[:-1], np.stack(minus), flat, a)
    with pytest.raises(ValueError, match="measure"):
        MVM(sensor, dm, measure="truth")
    # PCuReD's reference slopes from a measured flat frame
    pc = PCuReD(sensor, dm, training=3, photons=None, reference_frame=other.intensity(np.zeros((N, N))))
    assert pc.calibrated_on == "measured"
    assert not np.allclose(pc.reference[0], made["pcured"].reference[0])
