"""The Fried mirror, the zonal MVM and NOPE seeded by it on a
pyramid in the linear regime: N = 64, D = 16 detector pixels, a 17 x 17 mirror."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase
from fwfs_rt.metrics import add_photon_noise, relative_rms_error

from conftest import CATALOGUE, D, N


@pytest.fixture(scope="module")
def setup(pupil):
    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=1e-2)
    return sensor, dm, mvm


def truth(pupil, seed):
    return von_karman_phase(N, D, rms=0.1, seed=seed) * (pupil > 0)


def test_fried_geometry_and_bilinear_influence(pupil):
    dm = fwfs_rt.FriedDM(D, pupil)
    assert dm.pitch == 1.0 and dm.active.shape == (D + 1, D + 1)
    assert dm.actuators == dm.active.sum() and dm.active[D // 2, D // 2]
    assert not dm.active[0, 0]                   # the disc's corner is outside
    pos = dm.positions
    assert np.allclose(pos % 1.0, 0.5)           # at pixel corners
    c = np.zeros(dm.actuators)
    j = int(np.argmin(np.sum((pos - (N / 2 - 0.5)) ** 2, axis=1)))
    c[j] = 1.0
    ph = dm.phase(c)
    # bilinear at half a pitch: 1/4 on the 4 pixels around the corner, 0 elsewhere
    assert np.isclose(ph.sum(), 1.0) and np.isclose(ph.max(), 0.25) and np.count_nonzero(ph) == 4


def test_gaussian_influence_has_the_coupling(pupil):
    fine = fwfs_rt.disc_pupil(80, 64)
    dm = fwfs_rt.FriedDM(8, fine, influence="gaussian", coupling=0.2)
    c = np.zeros(dm.actuators)
    c[dm.actuators // 2] = 1.0
    ph = dm.phase(c)
    ya, xa = dm.positions[dm.actuators // 2]
    yy, xx = np.mgrid[:80, :80]
    expected = 0.2 ** (((yy - ya) ** 2 + (xx - xa) ** 2) / dm.pitch ** 2)
    expected[expected < 1e-4] = 0.0
    np.testing.assert_allclose(ph, expected, atol=1e-12)


def test_fit_reproduces_mirror_shapes(pupil, rng):
    dm = fwfs_rt.FriedDM(D, pupil)
    c = rng.normal(size=dm.actuators)
    ph = dm.phase(c)
    on = pupil > 0
    back = dm.phase(dm.fit(ph))
    # the fit's Tikhonov term (1e-6 relative) biases it at the 1e-5 level at most
    assert np.max(np.abs(back - ph)[on]) < 1e-4 * np.max(np.abs(ph))


def test_interaction_matrix_is_the_derivative_on_the_influence_functions(setup, pupil):
    sensor, dm, mvm = setup
    flat = np.zeros((N, N))
    flux = sensor.intensity(flat).sum()
    for j in (0, dm.actuators // 3, dm.actuators // 2):
        c = np.zeros(dm.actuators)
        c[j] = 1.0
        # full-frame signal s = I / sum I: for a phase mask sum I'h = 0, so ds = I'h / sum I
        expected = sensor.derivative(flat, dm.phase(c)).ravel() / flux
        err = np.linalg.norm(mvm.interaction[:, j] - expected) / np.linalg.norm(expected)
        assert err < 1e-3, err   # push-pull at 0.01 rad: second-order error ~ 1e-4


def test_mvm_noise_free_and_noise_tuned(setup, pupil):
    sensor, dm, mvm = setup
    t = truth(pupil, 3)
    fitting = relative_rms_error(dm.phase(dm.fit(t)), t, pupil)
    assert fitting < 1e-3   # one actuator per pixel corner: the mirror fits almost exactly
    # noise-free, weak regularisation: the error is the pyramid's non-linearity at
    # 0.1 rad (second-order terms, ~rms/2 = 5 % at most; measured 0.6 %), far above the
    # fitting error
    mvm.retune(1e-4)
    assert relative_rms_error(mvm.phase(sensor.intensity(t)), t, pupil) < 0.01
    # photon noise (1e4 photons per pupil pixel): tune a on one phase, judge on another;
    # the noise propagated through R adds ~6 % (measured 0.070 tuned at a = 1e-2, 0.074
    # with a = 1e-4); seeded noise, so the bound 0.085 leaves ~20 %
    rng = np.random.default_rng(0)
    tune = truth(pupil, 4)
    noisy_tune = add_photon_noise(sensor.intensity(tune), 1e4, rng)
    grid = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
    errors = []
    for a in grid:
        mvm.retune(a)
        errors.append(relative_rms_error(mvm.phase(noisy_tune), tune, pupil))
    best = grid[int(np.argmin(errors))]
    mvm.retune(best)
    noisy = add_photon_noise(sensor.intensity(t), 1e4, rng)
    e_tuned = relative_rms_error(mvm.phase(noisy), t, pupil)
    mvm.retune(1e-4)
    e_untuned = relative_rms_error(mvm.phase(noisy), t, pupil)
    mvm.retune(1e-2)
    assert e_tuned < 0.085 and e_tuned <= e_untuned, (best, e_tuned, e_untuned)
    assert np.all(np.isfinite(mvm.phase(noisy)))


def test_slopes_signal_mvm(pupil):
    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=1e-3, signal="slopes")
    assert mvm.interaction.shape == (2 * int((pupil > 0).sum()), dm.actuators)
    t = truth(pupil, 5)
    # noise-free: the pyramid's non-linearity at 0.1 rad (measured 1.3 %)
    assert relative_rms_error(mvm.phase(sensor.intensity(t)), t, pupil) < 0.02


def test_mvm_seeded_nope(setup, pupil):
    sensor, dm, mvm = setup
    t = truth(pupil, 6)
    frame = sensor.intensity(t)
    e_mvm = relative_rms_error(mvm.phase(frame), t, pupil)
    e_flat = relative_rms_error(fwfs_rt.Nope(sensor, iterations=5).reconstruct(frame).phase, t, pupil)
    seeded = fwfs_rt.Nope(sensor, iterations=5, seed=mvm, warm_start=True)
    e_seed = relative_rms_error(seeded.reconstruct(frame).phase, t, pupil)
    # noise-free: measured 0.037 of the MVM's error and 0.0084 of NOPE's from flat
    assert e_seed < 0.06 * e_mvm and e_seed < 0.015 * e_flat, (e_seed, e_mvm, e_flat)
    assert seeded.has_warm_state
    bad = frame.copy()
    bad[0, 0] = np.nan     # the seed is skipped, the core reports the frame
    assert seeded.reconstruct(bad).status == "non_finite_frame"


def test_save_and_load(setup, tmp_path, pupil):
    sensor, dm, mvm = setup
    path = tmp_path / "mvm.npz"
    mvm.save(path)
    again = fwfs_rt.MVM.load(path, sensor, dm)
    frame = sensor.intensity(truth(pupil, 7))
    np.testing.assert_array_equal(again.reconstruct(frame), mvm.reconstruct(frame))
    with pytest.raises(ValueError, match="path"):
        fwfs_rt.MVM.load(path, sensor, fwfs_rt.FriedDM(D // 2, pupil))


def test_bad_input(setup, pupil):
    sensor, dm, mvm = setup
    with pytest.raises(ValueError, match="n"):
        fwfs_rt.FriedDM(0, pupil)
    with pytest.raises(ValueError, match="influence"):
        fwfs_rt.FriedDM(D, pupil, influence="zonal")
    with pytest.raises(ValueError, match="coupling"):
        fwfs_rt.FriedDM(D, pupil, coupling=0.2)
    with pytest.raises(ValueError, match="coupling"):
        fwfs_rt.FriedDM(D, pupil, influence="gaussian", coupling=1.5)
    with pytest.raises(ValueError, match="commands"):
        dm.phase(np.zeros(dm.actuators + 1))
    with pytest.raises(ValueError, match="signal"):
        fwfs_rt.MVM(sensor, dm, signal="modal")
    flat = fwfs_rt.Sensor(pupil, CATALOGUE["flattened_pyramid"], dtype="float64")
    with pytest.raises(ValueError, match="not separated"):
        fwfs_rt.MVM(flat, dm, signal="slopes")
    with pytest.raises(ValueError, match="frame"):
        mvm.reconstruct(np.full((N, N), np.nan))
    with pytest.raises(ValueError, match="seed"):
        fwfs_rt.Nope(sensor, seed="mvm")


def test_cured_is_exact_on_fried_differences(pupil):
    """CuReD (both diagonal passes, domain decomposition) on exact Fried differences
    returns the mirror's own fit: the reconstructor adds nothing to the fitting error."""
    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, training=1)
    t = truth(pupil, 8)
    dx, dy = pc._fried_differences(t)
    fitted = dm.phase(dm.fit(t))
    for domains in (1, 2, 4):
        core = fwfs_rt._core.PCuReDF64(D, [int(v) for v in pc._valid.ravel()],
                                       [int(v) for v in pc._grid_index], [1.0], [1.0], domains)
        out = np.empty(dm.actuators)
        core.reconstruct(np.ascontiguousarray(dx * pc._valid), np.ascontiguousarray(dy * pc._valid), out)
        # equal to the fit up to piston and the unseen waffle (both removed by comparing
        # piston-free phases; waffle is not in a smooth phase's fit)
        assert relative_rms_error(dm.phase(out), fitted, pupil) < 1e-6, domains


def test_pcured_variants_and_seeded_nope(pupil):
    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    calibrated = fwfs_rt.PCuReD(sensor, dm)
    derived = fwfs_rt.PCuReD(sensor, dm, taps="derived")
    rng = np.random.default_rng(2)
    t = truth(pupil, 7)
    noisy = add_photon_noise(sensor.intensity(t), 1e4, rng)
    e_cal = relative_rms_error(calibrated.phase(noisy), t, pupil)
    e_der = relative_rms_error(derived.phase(noisy), t, pupil)
    # measured 0.422 and 0.431: the derived roof-model kernel is what the least squares
    # finds (the row structure, not the taps, limits an unmodulated pyramid; see the
    # README). Seeded noise: the figures move by rounding only; the band (+-7 %) catches
    # a change in the taps' fit, the slope normalisation or the references
    assert 0.39 < e_cal < 0.45 and 0.40 < e_der < 0.46, (e_cal, e_der)
    # the dominant taps (centre and neighbours) agree to 0.046 (measured); the tails differ more
    np.testing.assert_allclose((calibrated.taps_x / calibrated.taps_x[4])[3:6],
                               (derived.taps_x / derived.taps_x[4])[3:6], atol=0.06)
    e_flat = relative_rms_error(fwfs_rt.Nope(sensor, iterations=5).reconstruct(noisy).phase, t, pupil)
    e_seed = relative_rms_error(fwfs_rt.Nope(sensor, iterations=5, seed=calibrated)
                                .reconstruct(noisy).phase, t, pupil)
    # measured 0.089 against 0.42 (PCuReD) and 0.13 (5 iterations from flat)
    assert e_seed < 0.3 * e_cal and e_seed < 0.8 * e_flat, (e_seed, e_cal, e_flat)
    with pytest.raises(ValueError, match="taps"):
        fwfs_rt.PCuReD(sensor, dm, taps="learned")
    with pytest.raises(ValueError, match="dm"):
        fwfs_rt.PCuReD(sensor, fwfs_rt.FriedDM(D // 2, pupil))


def test_pcured_within_twice_the_mvm_for_a_modulated_pyramid(pupil):
    """With modulation the roof model holds better: calibrated PCuReD comes within 2x of
    a noise-tuned MVM (measured 1.29x at 2 lambda/D; asserted below 1.4x, seeded noise)."""
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, 16, modulation=2.0, D=D),
                            dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=1e-2)
    pc = fwfs_rt.PCuReD(sensor, dm)
    rng = np.random.default_rng(2)
    t = truth(pupil, 7)
    noisy = add_photon_noise(sensor.intensity(t), 1e4, rng)
    e_pc = relative_rms_error(pc.phase(noisy), t, pupil)
    e_mvm = relative_rms_error(mvm.phase(noisy), t, pupil)
    assert e_pc <= 1.4 * e_mvm, (e_pc, e_mvm)


def test_row_global_pcured_unmodulated_within_twice_the_mvm(setup, pupil):
    """Unmodulated, where the local taps give ~6x the MVM's error, the row-global
    preprocessing (docs/spec.md 9.2; each chord's differences from its own and the
    neighbouring rows of sx and sy) comes within 2x of a noise-tuned MVM (issue 14's
    target). Measured on these 4 phases (median): MVM (a = 3e-3, the best of 1e-3..1e-1)
    0.073, row-global 0.093 (1.26x), taps 0.44. Everything is seeded (training draws,
    noise), so only rounding moves the figures; the 1.5x bound leaves room for a
    different BLAS, and still fails a fit that lost the noise samples (0.142: 1.93x) or
    the neighbouring rows (w = 0: 0.123, 1.68x)."""
    sensor, dm, _ = setup
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=3e-3)
    rows = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global")
    assert rows.row_width == 1 and rows._core.row_width == 1
    rng = np.random.default_rng(2)
    truths = [truth(pupil, 1000 + s) for s in range(4)]
    noisy = [add_photon_noise(sensor.intensity(t), 1e4, rng) for t in truths]

    def err(rec, frames):
        return float(np.median([relative_rms_error(rec.phase(f), t, pupil) for f, t in zip(frames, truths)]))

    e_mvm, e_rows = err(mvm, noisy), err(rows, noisy)
    assert e_rows < 1.5 * e_mvm, (e_rows, e_mvm)
    # noise-free: measured 0.043 (an operator fitted with the noise samples trades some
    # noise-free accuracy for noise rejection; the noise-free fit gives 0.017)
    e_clean = err(rows, [sensor.intensity(t) for t in truths])
    assert e_clean < 0.06, e_clean
    with pytest.raises(ValueError, match="preprocessing"):
        fwfs_rt.PCuReD(sensor, dm, preprocessing="global")
    with pytest.raises(ValueError, match="row_width"):
        fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=D)


def test_float32_pcured_agrees_with_float64(pupil):
    """PCuReD<float> preprocesses in float (the 9-tap sums of float slopes), then
    integrates and averages in double; PCuReD<double> does all in double. On the same
    float32 slopes the commands differ by the taps' rounding: each difference is a sum
    of 9 products, rounded to ~9 x 2^-24 ~ 5e-7 of sum |h s| (the slopes' scale), and a
    command sums at most ~2 D such differences whose roundings are independent
    (~sqrt(2 D) x 5e-7 ~ 5e-6 of the slopes' scale, against commands ~D / 2 times that
    scale), plus the final rounding to float (6e-8): 1e-5 of the largest command bounds
    it with a margin (measured: 9e-8 at D = 16), and an error of the integration's own (a term lost, a sum in
    float32 over a line) would exceed it."""
    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, training=1, domains=2)
    sx, sy = (np.ascontiguousarray(s, np.float32) for s in pc._slopes(sensor.intensity(truth(pupil, 3))))
    args = (D, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index],
            list(pc.taps_x), list(pc.taps_y), 2)
    c32, c64 = np.empty(dm.actuators, np.float32), np.empty(dm.actuators)
    assert fwfs_rt._core.PCuReDF32(*args).reconstruct(sx, sy, c32) == "ok"
    assert fwfs_rt._core.PCuReDF64(*args).reconstruct(sx.astype(np.float64), sy.astype(np.float64), c64) == "ok"
    scale = np.max(np.abs(c64))
    assert scale > 0 and np.max(np.abs(c32 - c64)) < 1e-5 * scale


def test_row_global_core_equals_the_numpy_reference(setup, pupil):
    """The core's packed per-chord products against PCuReD.row_differences (NumPy, the
    dense operators' definition) fed to CuReD through unit taps: the same linear map,
    summed in another order, so float64 commands agree to ~1e-15 x sqrt(terms) relative
    (asserted 1e-10); the class's float32 core to float rounding (1e-5)."""
    sensor, dm, _ = setup
    rows = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=1, training=300, domains=2)
    sx, sy = rows._slopes(sensor.intensity(truth(pupil, 5)))
    args = (D, [int(v) for v in rows._valid.ravel()], [int(v) for v in rows._grid_index], [1.0], [1.0], 2)
    core = fwfs_rt._core.PCuReDF64(*args)
    core.set_row_operators(rows.wx, rows.wy)
    a, b = np.empty(dm.actuators), np.empty(dm.actuators)
    assert core.reconstruct(np.ascontiguousarray(sx, np.float64), np.ascontiguousarray(sy, np.float64), a) == "ok"
    dx, dy = rows.row_differences(sx, sy)
    fwfs_rt._core.PCuReDF64(*args).reconstruct(np.ascontiguousarray(dx), np.ascontiguousarray(dy), b)
    scale = np.max(np.abs(b))
    assert scale > 0 and np.max(np.abs(a - b)) < 1e-10 * scale
    c32 = rows.reconstruct(sensor.intensity(truth(pupil, 5)))
    assert np.max(np.abs(c32 - b)) < 1e-5 * scale
    # the operators' coefficients off the valid subapertures are zero (never read)
    off = ~rows._valid
    assert np.all(rows.wx[off] == 0) and np.all(rows.wy[off.T] == 0)


def test_influence_matrix_is_the_mirror_phase(setup, pupil, rng):
    sensor, dm, mvm = setup
    H = dm.influence_matrix()
    c = rng.normal(size=dm.actuators)
    assert H.shape == (int((pupil > 0).sum()), dm.actuators)
    np.testing.assert_allclose(H @ c, dm.phase(c)[pupil > 0], rtol=1e-12, atol=1e-12)
    # bilinear influence: each actuator reaches at most its 2 x 2 neighbouring pixels
    assert np.diff(H.tocsc().indptr).max() <= 4


def test_nope_reconstructor_beats_its_seed_in_the_non_linear_regime(setup, pupil):
    # a 1 rad rms phase the mirror can make: the MVM (linear about flat) is far off; 30
    # NOPE iterations from its phase, fitted without a prior, land close to the truth
    sensor, dm, mvm = setup
    t = dm.phase(dm.fit(von_karman_phase(N, D, rms=1.0, seed=21) * (pupil > 0)))
    frame = sensor.intensity(t)
    nr = fwfs_rt.NopeReconstructor(mvm, iterations=30, prior=0.0)
    e_mvm = relative_rms_error(mvm.phase(frame), t, pupil)
    e_nope = relative_rms_error(dm.phase(nr.reconstruct(frame)), t, pupil)
    assert e_nope < 0.2 * e_mvm, (e_nope, e_mvm)
    assert nr.last_status == "completed" and nr.last_iterations == 30
    assert set(nr.last_timings) == {"seed", "nope", "fit"} and nr.last_timings["nope"] > 0


def test_nope_reconstructor_prior_pulls_to_the_seed(setup, pupil):
    sensor, dm, mvm = setup
    frame = sensor.intensity(truth(pupil, 22) * 5)
    c_mvm = mvm.reconstruct(frame).astype(np.float64)
    strong = fwfs_rt.NopeReconstructor(mvm, iterations=10, prior=1e8).reconstruct(frame)
    free = fwfs_rt.NopeReconstructor(mvm, iterations=10, prior=0.0).reconstruct(frame)
    # the prior's weight dwarfs the data term: the fit moves by ~1/prior of its free step
    assert np.linalg.norm(strong - c_mvm) < 1e-5 * np.linalg.norm(free - c_mvm)
    assert np.all(np.isfinite(free))


def test_nope_reconstructor_bad_input(setup):
    sensor, dm, mvm = setup
    with pytest.raises(ValueError, match="seed"):
        fwfs_rt.NopeReconstructor(fwfs_rt.Nope(sensor))
    with pytest.raises(ValueError, match="prior"):
        fwfs_rt.NopeReconstructor(mvm, prior=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        fwfs_rt.NopeReconstructor(mvm, iterations=0)
