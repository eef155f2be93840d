"""The calibrated real-time model (fwfs_rt.calibrated, docs/spec.md section 4.10): fitted
from instrument frames alone, closer to the truth than the detector model on held-out
phases, and NOPE's `model` choice in the loop."""

import numpy as np
import pytest

from fwfs_rt import calibrated as cm
from fwfs_rt.pipeline import Pipeline
from fwfs_rt.sim.loop import BANDS, LoopConfig, LoopSystem, Telescope, closed_loop

SMALL = Telescope(diameter=4.0, subapertures=8, os=4)
ITERATIONS = 150   # L-BFGS limit of the tests' fits (the default is 300; the cost is flat by then)


class HiddenTruth:
    """The instrument as an RTC sees it: frames for a phase on the mirror, nothing else.
    Any other attribute (the truth's sensor, masks, pupil, oversampling) raises."""

    def __init__(self, truth):
        object.__setattr__(self, "_clean", truth.clean_frame)
        object.__setattr__(self, "calls", 0)

    def clean_frame(self, phase_fine):
        object.__setattr__(self, "calls", self.calls + 1)
        return self._clean(phase_fine)

    def __getattr__(self, name):
        raise AttributeError(f"the calibration read the truth's internals: {name!r}")


@pytest.fixture(scope="module")
def system():
    s = LoopSystem(SMALL)
    truth = s.truth
    s.truth = HiddenTruth(truth)            # the fit sees the instrument's frames only
    s._calibrated = cm.fit_model(s.instrument_frame, s.model, s.dm, iterations=ITERATIONS)
    s.fit_calls = s.truth.calls
    s.truth = truth
    return s


def test_the_fit_reads_only_instrument_frames(system):
    # the fit ran with the truth hidden behind its frame function: one frame per
    # calibration command, no other access (HiddenTruth raises on any)
    commands = cm.calibration_commands(system.dm)
    assert system.fit_calls == len(commands) == 1 + 4 * system.dm.actuators + 4 * 48
    rep = system.calibrated_model().report
    assert rep["frames"] == len(commands) and rep["cost_end"] < rep["cost_start"]
    # LoopSystem.calibrated_model itself goes through instrument_frame only
    s = LoopSystem(Telescope(diameter=4.0, subapertures=4, os=2))
    s.truth = HiddenTruth(s.truth)
    fit = s.calibrated_model()
    assert s.truth.calls == fit.report["frames"]


def _err(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_calibrated_frames_match_the_truth_better_on_held_out_phases(system):
    fit = system.calibrated_model()
    det = system.model
    cal = fit.sensor()
    dm = system.dm
    # held-out mirror shapes (another generator seed than the calibration's).
    # Measured on this system (150 iterations): relative frame error detector /
    # calibrated 0.205 / 0.084 at 0.3 rad rms (ratio 0.41), 0.22 / 0.16 at 1 rad (0.73).
    # Bounds: ratios 0.6 and 0.9, about 1.4x and 1.2x the measured ones, room for
    # other shapes; a fit that did nothing gives 1.
    for rms, bound in ((0.3, 0.6), (1.0, 0.9)):
        C = cm._smooth_shapes(dm, 10, np.random.default_rng(99)) * rms
        e_det = np.median([_err(det.intensity(dm.phase(c)), system.instrument_frame(c)) for c in C])
        e_cal = np.median([_err(cal.intensity(dm.phase(c)), system.instrument_frame(c)) for c in C])
        assert e_cal < bound * e_det, (rms, e_cal, e_det)
    # held-out von Karman phases on the fine grid (R band, 9.7 cm, a lagging loop's
    # residual: 10 % of the mirror-fitted part left): their unresolved part dominates both
    # models' error (measured 0.73-0.89 detector, 0.65-0.80 calibrated, ratio ~0.9), so
    # the bound is only that the calibrated model is the closer one on the median
    N, o = SMALL.N, SMALL.os
    atm = system.atmosphere(0.097, seed=3)
    e_det, e_cal = [], []
    for _ in range(6):
        for _ in range(20):
            atm.step()
        ph = atm.phase(BANDS["R"])
        res = ph - 0.9 * system.dm_fine.phase(system.dm_fine.fit(ph))
        truth = system.truth.clean_frame(res)
        coarse = res.reshape(N, o, N, o).mean(axis=(1, 3))
        e_det.append(_err(det.intensity(coarse), truth))
        e_cal.append(_err(cal.intensity(coarse), truth))
    assert np.median(e_cal) < np.median(e_det), (e_cal, e_det)


def test_the_loop_runs_nope_on_each_model(system):
    kw = dict(steps=12, settle=4, seed=1, sensing=BANDS["R"], r0=0.157, iterations=3)
    res = closed_loop(system, "mvm+nope", model="calibrated", **kw)
    assert res.parameters["model"] == "calibrated" and res.nope["statuses"] == {"ok": 12}
    pipe = system.reconstructor("mvm+nope", model="calibrated")
    assert isinstance(pipe, Pipeline) and pipe.sensor is system.nope_sensor("calibrated")
    assert system.reconstructor("mvm+nope", model="detector").sensor is system.model
    fine = system.reconstructor("mvm+nope", model="fine", iterations=2)
    assert type(fine).__name__ == "OversampledNope"
    # the Python engine (the warm restart) iterates on the calibrated model too
    py = system.reconstructor("mvm+nope", model="calibrated", engine="python")
    assert py.sensor is system.nope_sensor("calibrated") and py.seed.sensor is system.model


def test_bad_input():
    with pytest.raises(ValueError, match="model"):
        LoopConfig(model="oversampled")
    s = LoopSystem(Telescope(diameter=4.0, subapertures=4, os=2))
    with pytest.raises(ValueError, match="model"):
        s.reconstructor("mvm+nope", model="truth")
    with pytest.raises(ValueError, match="channels"):
        cm.fit_model(s.instrument_frame, s.model, s.dm, channels=3)
    with pytest.raises(ValueError, match="measure"):
        cm.fit_model(lambda c: np.zeros((3, 3)), s.model, s.dm, commands=np.zeros((1, s.dm.actuators)))
    with pytest.raises(ValueError, match="commands"):
        cm.fit_model(s.instrument_frame, s.model, s.dm, commands=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="measure"):
        cm.fit_model("frames", s.model, s.dm)
    with pytest.raises(ValueError, match="signal_weight"):
        cm.fit_model(s.instrument_frame, s.model, s.dm, signal_weight=-1.0)


def test_the_signal_term_fits_the_push_pull_signals_closer():
    # a tiny system (4 x 4, os 2): the same data with and without the signals' term; the
    # term's own measure (the relative error of the push-pull signals) must fall with it.
    # Both fits start from the same model and stop at the same iteration count, and the
    # term adds weight only on that measure, so a fit with it ending worse would mean a
    # wrong gradient or wrong pairs. Measured at 60 iterations: 0.51 at the start, 0.80
    # after the frames-only fit (it trades the response for the frames' level), 0.48 with
    # the term: the bound (below the frames-only fit) leaves a 1.7x margin.
    s = LoopSystem(Telescope(diameter=4.0, subapertures=4, os=2))
    C = cm.calibration_commands(s.dm, amplitudes=(0.05, 0.3), shapes=4)
    pairs = [(1 + j, 1 + s.dm.actuators + j) for j in range(s.dm.actuators)]

    def signal_error(fit):
        sen = fit.sensor()
        num = den = 0.0
        for i, j in pairs:
            d = (s.instrument_frame(C[i]) - s.instrument_frame(C[j])) / 0.1
            m = (sen.intensity(s.dm.phase(C[i])) - sen.intensity(s.dm.phase(C[j]))) / 0.1
            num, den = num + np.sum((m - d) ** 2), den + np.sum(d ** 2)
        return np.sqrt(num / den)

    plain = cm.fit_model(s.instrument_frame, s.model, s.dm, commands=C, iterations=60)
    signal = cm.fit_model(s.instrument_frame, s.model, s.dm, commands=C, iterations=60, signal_weight=1.0)
    assert signal.report["pairs"] == (len(C) - 1) // 2
    assert signal_error(signal) < signal_error(plain), (signal_error(signal), signal_error(plain))


def test_loop_command_takes_the_model(tmp_path, capsys):
    import json

    import fwfs_rt.cli

    args = ["loop", "--reconstructor", "mvm+nope", "--diameter", "4", "--subapertures", "4", "--os", "2",
            "--band", "R", "--iterations", "2", "--steps", "10", "--settle", "2", "--output", str(tmp_path)]
    assert fwfs_rt.cli.main(args + ["--model", "calibrated"]) == 0
    assert "long-exposure Strehl" in capsys.readouterr().out
    assert json.loads((tmp_path / "loop.json").read_text())["parameters"]["model"] == "calibrated"
    with pytest.raises(SystemExit) as exc:
        fwfs_rt.cli.main(args + ["--model", "truth"])
    assert exc.value.code == 2
