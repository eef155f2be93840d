"""Mirror registration and actuator health from push-pull data (fwfs_rt.registration),
the mirror's registration shift and frozen actuators in the core (FriedDM, the commands
fit, the pipeline), MVM.without, and the supervisor's recovery from a pupil shift and a
stuck actuator in the closed loop (fwfs_rt.sim.faults)."""

from dataclasses import replace

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.registration import identify_shift, model_interaction, unresponsive
from fwfs_rt.reconstructors import MVM
from fwfs_rt.sim.faults import Fault, fault_table
from fwfs_rt.sim.loop import LoopConfig, LoopSystem, Telescope, closed_loop

SMALL = Telescope(diameter=4.0, subapertures=8, os=4)


@pytest.fixture(scope="module")
def system():
    return LoopSystem(SMALL)


def instrument(system, roll=(0, 0), stuck=None):
    """The truth's noise-free frame for commands c with the sensor seeing the mirror
    rolled by `roll` fine pixels (dy, dx) and actuator `stuck` held at 0.3 rad."""
    def measure(c):
        c = np.array(c, dtype=np.float64)
        if stuck is not None:
            c[stuck] = 0.3
        phase = np.roll(system.dm_fine.phase(c), roll, axis=(0, 1))
        return system.truth.clean_frame(phase)
    return measure


# ---- the core: a shifted mirror, frozen actuators ---------------------------------------

def test_shifted_mirror_is_the_rolled_one():
    """A whole-pixel shift of the mirror is its phase rolled by that many pixels (the
    bilinear influence sampled at the same offsets): equal to float64 rounding."""
    N, D = 32, 8
    pupil = fwfs_rt.disc_pupil(N, D)
    dm = fwfs_rt.FriedDM(D, pupil)
    c = np.random.default_rng(0).normal(size=dm.actuators)
    for shift in ((0.0, 1.0), (-2.0, 0.0), (1.0, -1.0)):
        moved = dm.registered(shift=shift)
        assert moved.shift == shift and moved.actuators == dm.actuators
        np.testing.assert_allclose(moved.positions, dm.positions + np.array(shift), atol=1e-12)
        want = np.roll(dm.phase(c), (int(shift[0]), int(shift[1])), axis=(0, 1))
        np.testing.assert_allclose(moved.phase(c), want, atol=1e-12)
    with pytest.raises(ValueError, match="shift"):
        fwfs_rt.FriedDM(D, pupil, shift=(0.0, np.nan))
    with pytest.raises(ValueError, match="shift"):
        fwfs_rt.FriedDM(D, pupil, shift=(1.0,))
    with pytest.raises(ValueError, match="frozen"):
        fwfs_rt.FriedDM(D, pupil, frozen=[0])          # a corner actuator: not an active one


def test_pipeline_holds_frozen_actuators_and_mvm_without_matches_numpy(system):
    model, dm = system.model, system.dm
    mvm = system.linear("mvm", calibration="model")
    j = dm.actuators // 2
    without = mvm.without([j])
    # independent reference: the regularised solve on the other columns (NumPy)
    keep = np.arange(dm.actuators) != j
    D, L = mvm.interaction[:, keep], dm.laplacian()[:, keep]
    a = mvm.regularisation * np.trace(D.T @ D) / np.trace(L.T @ L)
    want = np.linalg.solve(D.T @ D + a * L.T @ L, D.T)
    np.testing.assert_allclose(without.R[keep], want, rtol=1e-10, atol=1e-12)
    assert np.all(without.R[j] == 0) and np.any(mvm.R[j] != 0)
    assert without.retuned(2e-2).R[j].tolist() == [0.0] * without.R.shape[1]   # retuning keeps it out
    grid = np.flatnonzero(dm.active.ravel())
    for iterations in (0, 3):
        pipe = fwfs_rt.Pipeline(model, dm, seed=mvm, iterations=iterations, gain=0.5, dtype="float64")
        assert pipe.reconfigure(seed=without, mirror=pipe.dm.registered(frozen=[grid[j]]))
        rng = np.random.default_rng(iterations)
        flat = model.intensity(np.zeros((model.N, model.N)))
        moved = 0.0
        for _ in range(5):
            phase = dm.phase(rng.normal(scale=0.3, size=dm.actuators))
            res = pipe.process(model.intensity(phase) + 1e-3 * rng.normal(size=flat.shape))
            assert res.status in ("ok", "seed_only")
            assert res.commands[j] == 0.0       # the integrator never moves it
            moved += float(np.abs(np.delete(res.commands, j)).sum())
        assert moved > 0
        assert list(pipe.dm.frozen) == [grid[j]]
        assert list(pipe.calibration["frozen"]) == [grid[j]]


def test_mvm_without_held_columns_matches_numpy_and_survives_a_file(system, tmp_path):
    """`without(j, held=D0)`: actuator j reconstructed with D0's column (its response
    before it stuck), its row of R zero. Independent reference: the full regularised
    solve on D with column j replaced, row j zeroed (NumPy; float64 solves of the same
    system agree to rounding). With D0 = D itself it is the full MVM with row j zeroed,
    so the others' rows do not depend on whether j's response is still there."""
    dm = system.dm
    mvm = system.linear("mvm", calibration="model")
    j = dm.actuators // 2
    rng = np.random.default_rng(3)
    D0 = mvm.interaction * (1 + 0.1 * rng.normal(size=mvm.interaction.shape))
    held = mvm.without([j], held=D0)
    D = mvm.interaction.copy()
    D[:, j] = D0[:, j]
    L = dm.laplacian()
    a = mvm.regularisation * np.trace(D.T @ D) / np.trace(L.T @ L)
    want = np.linalg.solve(D.T @ D + a * L.T @ L, D.T)
    want[j] = 0
    np.testing.assert_allclose(held.R, want, rtol=1e-9, atol=1e-12)
    same = mvm.without([j], held=mvm.interaction)
    full = mvm.R.copy()
    full[j] = 0
    np.testing.assert_allclose(same.R, full, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(held.R - mvm.without([j]).R)) > 1e-6    # not the other scheme
    with pytest.raises(ValueError, match="held"):
        mvm.without([j], held=D0[:, :-1])
    held.save(tmp_path / "held.npz")
    back = MVM.load(tmp_path / "held.npz", system.model, dm)
    np.testing.assert_array_equal(back.held_columns, held.held_columns)
    np.testing.assert_allclose(back.retuned(2e-2).R, held.retuned(2e-2).R, rtol=1e-12, atol=1e-15)


def test_reconfigure_checks_its_options_and_mirror(system):
    pipe = fwfs_rt.Pipeline(system.model, system.dm, seed=system.linear("mvm", calibration="model"),
                            iterations=2)
    bad = {"iterations": -1, "alpha": 2.0, "prior": -0.1, "saturation": np.inf, "max_saturated": 1.5,
           "lock_factor": 0.5, "lock_frames": 0, "lock_memory": 2.5}
    for k, v in bad.items():
        with pytest.raises(ValueError, match=f"^{k}: expected"):
            pipe.reconfigure(**{k: v})
    with pytest.raises(ValueError, match="not an option"):
        pipe.reconfigure(gain=0.1)
    other = fwfs_rt.FriedDM(system.dm.n, system.dm.pupil, active=np.ones_like(system.dm.active))
    with pytest.raises(ValueError, match="mirror"):
        pipe.reconfigure(mirror=other)
    assert pipe.calibration["options"]["iterations"] == 2          # nothing was handed over
    assert pipe.reconfigure(iterations=3, lock_factor=0.0, mirror=pipe.dm.registered(shift=(0.0, 0.25)))
    assert pipe.iterations == 3 and pipe.calibration["mirror_shift"] == (0.0, 0.25)


def test_registration_and_frozen_actuators_survive_a_file(system, tmp_path):
    pipe = fwfs_rt.Pipeline(system.model, system.dm.registered(shift=(0.125, -0.5), frozen=[40]),
                            seed=system.linear("mvm", calibration="model"), iterations=1)
    pipe.save(tmp_path / "p.fits")
    back = fwfs_rt.Pipeline.load(tmp_path / "p.fits")
    assert back.dm.shift == (0.125, -0.5) and list(back.dm.frozen) == [40]
    frame = system.model.intensity(system.dm.phase(np.full(system.dm.actuators, 0.05)))
    np.testing.assert_array_equal(pipe.process(frame).commands, back.process(frame).commands)


# ---- identification from push-pull data -------------------------------------------------

@pytest.fixture(scope="module")
def reference(system):
    return MVM(system.model, system.dm, measure=instrument(system)).interaction


@pytest.mark.parametrize("roll, tolerance", [((0, 2), 0.02), ((0, -4), 0.02), ((-2, 2), 0.02),
                                             ((0, -1), 0.1), ((1, 2), 0.1)])
def test_identify_shift_recovers_a_known_shift(system, reference, roll, tolerance):
    """The truth sees the mirror rolled by whole fine pixels (1/os = 0.25 detector pixel
    each, so the true shift is exact); the fit uses only the reference calibration. At
    whole and half pitches (0.5, 1 pixel here) the interpolation of a moved influence by
    its neighbours' is symmetric about the true centre, so the fit is unbiased: 0.02
    pixel allows for the fit's resolution and the truth's sub-pixel averaging. Between
    them (a quarter pitch) a shifted hat is not the mix of two hats and the fit is
    biased towards the nearer half pitch: measured 0.02-0.06 pixel on this system,
    hence 0.1 there. Both are well under the 0.25 by which an identification that did
    nothing, or took the wrong axis or sign, misses."""
    measured = MVM(system.model, system.dm, measure=instrument(system, roll)).interaction
    got = identify_shift(measured, reference, system.dm)
    true = np.array(roll) / SMALL.os
    assert np.max(np.abs(np.array(got["shift"]) - true)) < tolerance, (got, true)
    assert got["misfit"] < got["misfit_zero"], got


def test_unresponsive_finds_a_stuck_actuator_and_no_live_one(system, reference):
    j = system.dm.actuators // 2 + 3
    stuck = MVM(system.model, system.dm, measure=instrument(system, (0, 2), stuck=j)).interaction
    assert unresponsive(stuck, reference, system.dm).tolist() == [j]
    # a 0.5-pixel misregistration alone moves no live interior actuator's response below
    # 10 % of its own (the measured smallest ratio is printed on failure)
    shifted = MVM(system.model, system.dm, measure=instrument(system, (0, 2))).interaction
    ratio = np.linalg.norm(shifted, axis=0) / np.linalg.norm(reference, axis=0)
    assert unresponsive(shifted, reference, system.dm).size == 0, ratio.min()
    got = identify_shift(stuck, reference, system.dm, exclude=[j])
    assert abs(got["shift"][1] - 0.5) < 0.05 and abs(got["shift"][0]) < 0.05, got
    with pytest.raises(ValueError, match="measured, reference"):
        unresponsive(stuck[:, :-1], reference, system.dm)


def test_identify_shift_on_the_model_itself_is_exact_at_whole_pitches(system):
    """On the detector model a whole-pitch shift moves every influence onto its
    neighbour's exactly, so the interpolation is exact and the fit finds it to its
    resolution (1e-3 pitch)."""
    d0 = model_interaction(system.model, system.dm, (0.0, 0.0))
    np.testing.assert_allclose(d0, system.linear("mvm", calibration="model").interaction, rtol=1e-12, atol=1e-15)
    d1 = model_interaction(system.model, system.dm, (-1.0, 1.0))
    got = identify_shift(d1, d0, system.dm)
    assert np.allclose(got["shift"], (-1.0, 1.0), atol=2e-3) and got["misfit"] < 1e-6, got


# ---- the closed loop --------------------------------------------------------------------

@pytest.fixture(scope="module")
def loop_config():
    return LoopConfig(steps=300, settle=60, seed=1, supervise=True)


@pytest.mark.parametrize("kind", ["mvm", "mvm+nope"])
def test_loop_recovers_from_a_pupil_shift(system, loop_config, kind):
    """After a 0.5-pixel pupil shift at step 100 the supervisor recalibrates, identifies
    the shift from the push-pull frames, re-registers the mirror, and the residual comes
    back to its level before the fault (fault_table's criterion: every 10-step average
    within 10 % of the 50 steps before it)."""
    changes = {"mvm": dict(gain=0.3), "mvm+nope": dict(gain=0.2, prior=0.3, iterations=5)}[kind]
    fault = Fault("pupil_shift", 100, 0, shift=0.5)
    table = fault_table(system, reconstructors={kind: changes}, faults=(fault,), config=loop_config)
    row, = table["rows"]
    assert row["non_finite_commands"] == 0
    assert "mirror re-registered" in row["actions"], row["actions"]
    shift = row["identified"][0]["shift"]
    assert abs(shift[1] - 0.5) < 0.05 and abs(shift[0]) < 0.05, row["identified"]
    assert row["recover"] is not None, row


def test_loop_recovers_from_a_stuck_actuator_to_the_reachable_level(system, loop_config):
    """A stuck actuator is found by its missing push-pull response after the wind-up
    triggers a recalibration, and frozen; the loop then comes back to the level of a
    loop that knew from the start (the paired run with the same stuck command)."""
    fault = Fault("stuck_actuator", 100, 0)
    table = fault_table(system, reconstructors={"mvm+nope": dict(gain=0.2, prior=0.3, iterations=5)},
                        faults=(fault,), config=loop_config)
    row, = table["rows"]
    assert row["non_finite_commands"] == 0
    assert "frozen" in row["actions"], row["actions"]
    assert row["reachable_strehl"] is not None and row["recover"] is not None, row
