"""Row-global PCuReD calibrated like a real system (fwfs_rt.PCuReD ``measure=``, the loop's
``"pcured-rg"``): its operators fitted on the instrument's push-pull slope response
through the mirror and its reference from the instrument's flat frame, instead of the
model's linearisation; and in closed loop through the pipeline (small scale)."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase
from fwfs_rt.sim.loop import LoopSystem, Telescope, closed_loop

N, D = 32, 8


@pytest.fixture(scope="module")
def small():
    return LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))


def test_measured_response_is_the_model_derivative_through_the_mirror():
    """measure = the model through the mirror: the push-pull slope response of each
    actuator (amplitude 0.01 rad) equals the model's exact derivative along the
    actuator's mirror shape, linearised through the slopes. The central difference's
    error is third order, ~a^2 = 1e-4 of the response: asserted 1e-3 of the largest."""
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", training=40, photons=None,
                        measure=lambda c: sensor.intensity(dm.phase(c)))
    assert pc.rows_calibrated_on == "measured" and pc.calibrated_on == "measured"
    assert pc.interaction.shape == (dm.actuators, 2 * D * D)
    geo = sensor.geometry_core(np.float64)
    sx, sy = np.empty((D, D)), np.empty((D, D))

    def slopes(frame):
        assert geo.slopes(np.ascontiguousarray(frame), sx, sy)
        return np.concatenate([sx.ravel(), sy.ravel()])

    zero = np.zeros((N, N))
    flat = sensor.intensity(zero)
    valid = np.concatenate([pc._valid.ravel()] * 2)
    e = 1e-4
    for a in (0, dm.actuators // 3, dm.actuators // 2, dm.actuators - 1):
        c = np.zeros(dm.actuators)
        c[a] = 1.0
        dI = sensor.derivative(zero, dm.phase(c))
        want = (slopes(flat + e * dI) - slopes(flat - e * dI)) / (2 * e) * valid
        scale = np.max(np.abs(want))
        assert scale > 0 and np.max(np.abs(pc.interaction[a] - want)) < 1e-3 * scale, a
    # the reference is the measured flat frame's slopes (here the model's)
    ref = sensor.slopes(flat)
    assert np.allclose(pc.reference[0], ref[0], rtol=0, atol=1e-12)


def test_instrument_calibration_beats_the_model_one_on_the_instrument(small):
    """On the truth sensor's frames of mirror shapes (von Karman, 0.15 rad rms), the
    row-global operators fitted on the truth's push-pull response reconstruct the
    commands far better than those fitted on the detector model's linearisation (whose
    interaction matrix is ~40 % off the truth's, docs/spec.md 4.10): measured 0.11
    against 1.08 relative error (median of 8) at this scale; asserted < 0.25 and < half
    the model's."""
    ins = small.linear("pcured-rg", photons=1e4, calibration="instrument")
    mod = small.linear("pcured-rg", photons=1e4, calibration="model")
    assert (ins.rows_calibrated_on, mod.rows_calibrated_on) == ("measured", "model")
    # the reference: the truth's flat frame's slopes
    flat = small.instrument_frame(np.zeros(small.dm.actuators))
    assert np.allclose(ins.reference[0], small.model.slopes(flat)[0], rtol=0, atol=1e-12)
    Nm, n = small.model.N, small.dm.n
    errs = {"ins": [], "mod": []}
    for k in range(8):
        c = small.dm.fit(von_karman_phase(Nm, n, rms=0.15, seed=100 + k) * (small.model.pupil > 0))
        frame = small.instrument_frame(c)
        for name, r in (("ins", ins), ("mod", mod)):
            got = r.reconstruct(frame).astype(np.float64)
            d = (got - got.mean()) - (c - c.mean())
            errs[name].append(np.linalg.norm(d) / np.linalg.norm(c - c.mean()))
    e_ins, e_mod = np.median(errs["ins"]), np.median(errs["mod"])
    assert e_ins < 0.25 and e_ins < 0.5 * e_mod, (e_ins, e_mod)


def test_pcured_rg_closes_the_loop_through_the_pipeline(small):
    """``"pcured-rg"`` runs through the real-time pipeline seeded by the row-global
    operators; a short R-band loop stays finite and corrects: its residual falls well
    below the open loop's (measured 0.21 of it at this scale, the MVM 0.30 at the same gain; asserted < 0.6)."""
    rec = small.reconstructor("pcured-rg")
    assert isinstance(rec, fwfs_rt.Pipeline) and rec.calibration["row_width"] == 1
    r = closed_loop(small, "pcured-rg", steps=80, settle=30, gain=0.5, sensing=0.7e-6, r0=0.157, seed=3)
    assert r.non_finite_commands == 0
    assert np.mean(r.residual_rms[30:]) < 0.6 * np.mean(r.open_loop_rms[30:])


def test_measure_bad_input():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    with pytest.raises(ValueError, match="measure: only with preprocessing='row-global'"):
        fwfs_rt.PCuReD(sensor, dm, measure=lambda c: sensor.intensity(dm.phase(c)))
    with pytest.raises(ValueError, match="measure: expected a function"):
        fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", measure=3)
    with pytest.raises(ValueError, match="amplitude"):
        fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", amplitude=0.0,
                       measure=lambda c: sensor.intensity(dm.phase(c)))
