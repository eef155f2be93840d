"""The MVM with modal optical-gain compensation (fwfs_rt.reconstructors.og): the lock-in
estimator on a synthetic closed loop with known gains, the compensated reconstructor on a
sensor whose optical gain is known, and the closed loop."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.reconstructors import MVM, OGMVM, ModalGainEstimator
from fwfs_rt.reconstructors.og import modal_basis


def _synthetic_loop(gains, response, cycles, window, windows, amplitude, noise, drift, seed=0):
    """A modal closed loop: y = t g (phi - m) + noise, an integrator (gain 0.4, the
    modal gains compensated by 1/t only) with a 2-frame delay, probes added after it;
    phi a random walk (the turbulence's drift). Returns the estimates of every window."""
    rng = np.random.default_rng(seed)
    est = ModalGainEstimator(cycles, window, response, clip=(0.05, 2.0))   # gains down to 0.15
    P = len(gains)
    phi, c = np.zeros(P), np.zeros(P)
    sent = [np.zeros(P), np.zeros(P)]
    w = 2 * np.pi * np.asarray(cycles) / window
    out = []
    for t in range(window * windows + 1):
        phi = phi + drift * rng.standard_normal(P)
        m = sent.pop(0)
        y = response * gains * (phi - m) + noise * rng.standard_normal(P)
        g = est.add(t, y, m)
        if g is not None:
            out.append(g)
        c = c + 0.4 * y / response
        sent.append(c + amplitude * np.sin(w * t))
    return np.array(out)


def test_estimator_recovers_known_gains():
    gains = np.array([0.15, 0.3, 0.5, 0.8, 1.0, 1.3])
    response = np.array([1.0, 0.98, 0.95, 0.9, 0.8, 0.6])
    cycles, window, windows, a, sigma = (11, 13, 17, 19, 23, 29), 100, 8, 0.1, 0.01
    est = _synthetic_loop(gains, response, cycles, window, windows, a, sigma, drift=0.002)
    assert est.shape == (windows, 6)
    # Tolerance from the lock-in's noise: over a window the Hann-weighted DFT of the
    # differenced white noise has rms sigma sqrt(sum w^2) |2 sin(w/2)| = sigma sqrt(3W/8)
    # |2 sin|, the probe's a/2 (sum w) |2 sin| |S| = a W/4 |2 sin| |S| (S = 1/(1+L) the
    # closed loop's sensitivity at the probe, |S| >= 1/2 here: the loop's bandwidth is
    # far below 110 Hz); so one window's relative error of t g has rms at most
    # 2 * 4 sigma sqrt(3/(8W)) / (a t g). The random walk's increments (drift t g = 0.002
    # at most) add a white term below sigma. Averaging the windows divides by sqrt(K);
    # 5 of those rms is the tolerance (relative to g). Measured: well inside.
    rel_rms = 2 * 4 * sigma * np.sqrt(3 / (8 * window)) / (a * response * gains) / np.sqrt(windows)
    mean = est.mean(axis=0)
    assert np.all(np.abs(mean - gains) / gains < 5 * rel_rms + 1e-3), (mean, gains, rel_rms)
    # and the same tolerance holds with noise 10x larger as the bound scales with it
    est = _synthetic_loop(gains, response, cycles, window, windows, a, 10 * sigma, drift=0.002, seed=1)
    assert np.all(np.abs(est.mean(axis=0) - gains) / gains < 50 * rel_rms), est.mean(axis=0)


def test_estimator_checks_its_input():
    with pytest.raises(ValueError, match="cycles"):
        ModalGainEstimator((11, 11), 100)
    with pytest.raises(ValueError, match="cycles"):
        ModalGainEstimator((60,), 100)            # above the window's Nyquist
    with pytest.raises(ValueError, match="response"):
        ModalGainEstimator((11, 13), 100, response=[1.0])


@pytest.fixture(scope="module")
def small():
    pupil = fwfs_rt.disc_pupil(32, 12)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(32, 8), dtype="float64")
    dm = fwfs_rt.FriedDM(12, pupil)
    return sensor, dm, MVM(sensor, dm, regularisation=1e-3)


def test_modal_basis_is_the_mirrors_modes(small):
    sensor, dm, _ = small
    B, B_inv, visible = modal_basis(dm)
    assert np.allclose(B_inv @ B, np.eye(dm.actuators), atol=1e-8)
    on = dm.pupil > 0
    # the first modes have unit pupil-rms phase (the ridge of 1e-6 changes it by ~1e-6)
    rms = [np.sqrt(np.mean(dm.phase(B[:, j])[on] ** 2)) for j in range(1, 20)]
    assert np.allclose(rms, 1.0, atol=1e-3)
    assert 0.5 * on.sum() < visible <= dm.actuators


def test_og_mvm_recovers_a_known_optical_gain(small):
    # A sensor whose optical gain is known: the frames are the model's for the phase
    # scaled by g (in the linear regime every mode reads g times weaker), the residual
    # a small drifting mirror shape. The compensated MVM's estimates of every probed mode
    # recover g; the tolerance is that of the estimator test above for this loop's
    # residual (a few 0.01 rad of drift per window against probes of 0.05 rad) plus the
    # model's non-linearity at 0.1 rad (~1 %): 10 %.
    sensor, dm, mvm = small
    g_true = 0.5
    og = OGMVM(mvm, probes=6, amplitude=0.05, window=100, smoothing=1.0)
    rng = np.random.default_rng(3)
    from fwfs_rt.sim.atmosphere import von_karman_phase

    phi = 0.02 * dm.fit(von_karman_phase(32, 12, rms=1.0, seed=4))
    c = np.zeros(dm.actuators)
    sent = [c.copy(), c.copy()]
    og.reset()
    for t in range(401):
        phi = phi + 0.001 * rng.standard_normal(dm.actuators)
        applied = sent.pop(0)
        frame = sensor.intensity(dm.phase(g_true * (phi - applied)))
        r = og.reconstruct(frame, applied=applied)
        c = c + 0.3 * r
        sent.append(c + og.probe())
    assert len(og.updates) == 4
    last = np.array(og.updates[-1][1])
    assert np.all(np.abs(last - g_true) < 0.1 * g_true), last
    # the installed reconstructor is B diag(1/g) B^-1 R
    R_og = (og.B * (1 / og.gains)) @ (og.B_inv @ mvm.R)
    assert np.allclose(og._core_mvm.R, R_og)
    og.reset()
    assert np.allclose(og._core_mvm.R, mvm.R, atol=1e-9 * np.abs(mvm.R).max())


def test_og_mvm_checks_its_input(small):
    _, _, mvm = small
    with pytest.raises(ValueError, match="mvm"):
        OGMVM("mvm")
    with pytest.raises(ValueError, match="probes"):
        OGMVM(mvm, probes=0)
    with pytest.raises(ValueError, match="probed"):
        OGMVM(mvm).set_gains([1.0])
    with pytest.raises(ValueError, match="window"):
        OGMVM(mvm, window=30)                     # too short for 6 probes below its Nyquist


def test_og_mvm_closes_the_loop():
    from fwfs_rt.sim.loop import LoopSystem, Telescope, closed_loop

    system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))
    # R band, 15.7 cm: the pyramid's optical gains are well below 1; the loop runs,
    # estimates every window, and closes (residual below half the open loop's: the
    # criterion of the e2e tests)
    res = closed_loop(system, "mvm-og", r0=0.157, sensing=0.7e-6, gain=0.4, steps=320, settle=100, seed=1)
    assert len(res.og_updates) == 3
    g = np.array([u["gains"] for u in res.og_updates])
    assert np.all((g >= 0.25) & (g <= 2.0)) and np.mean(g) < 0.9
    assert np.mean(res.residual_rms[100:]) < 0.5 * np.mean(res.open_loop_rms[100:])
    assert res.parameters["calibration"] == "instrument" and np.isfinite(res.strehl)


def test_loop_command_takes_mvm_og_and_the_calibration(tmp_path, capsys):
    import fwfs_rt.cli

    args = ["loop", "--reconstructor", "mvm-og", "--diameter", "4", "--subapertures", "8", "--os", "4",
            "--steps", "130", "--settle", "10", "--og-window", "60", "--output", str(tmp_path)]
    assert fwfs_rt.cli.main(args + ["--calibration", "model"]) == 0
    assert "long-exposure Strehl" in capsys.readouterr().out
    import json

    data = json.loads((tmp_path / "loop.json").read_text())
    assert data["parameters"]["calibration"] == "model" and len(data["og_updates"]) == 2
    with pytest.raises(SystemExit) as exc:
        fwfs_rt.cli.main(args + ["--calibration", "truth"])
    assert exc.value.code == 2
