"""A short, small closed loop: it converges, and its long-exposure Strehl agrees with the
Marechal estimate where both are valid."""

import numpy as np

import fwfs_rt
from fwfs_rt.sim.loop import closed_loop


def test_short_loop_converges_and_strehl_matches_marechal():
    res = closed_loop(subapertures=8, os=4, diameter=4.0, steps=80, settle=30, seed=2)
    tail = res.residual_rms[-30:].mean()
    assert tail < 0.5 * res.open_loop_rms[-30:].mean(), (tail, res.open_loop_rms.mean())
    # residual variance below ~1 rad^2: the Marechal approximation holds; the long
    # exposure also carries the residual's slow wander, hence 0.1 in Strehl
    assert tail < 1.0
    assert abs(res.strehl - res.marechal) < 0.1, (res.strehl, res.marechal)
    assert set(res.seconds) == {"atmosphere", "truth sensor", "reconstruction", "mirror", "science"}
    assert np.all(np.isfinite(res.short_strehl)) and res.short_strehl.max() <= 1.0 + 1e-9


def test_fine_mirror_takes_the_reconstructors_actuators(pupil):
    coarse = fwfs_rt.FriedDM(16, pupil)
    fine = fwfs_rt.FriedDM(16, fwfs_rt.disc_pupil(256, 64), active=coarse.active)
    assert fine.actuators == coarse.actuators
    assert np.array_equal(fine.active, coarse.active)
