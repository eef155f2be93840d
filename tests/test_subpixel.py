"""The sub-pixel phase model (``--model subpixel``, fwfs_rt.reconstructors.subpixel;
docs/spec.md section 4.12): its focal field is the fine field's spectrum on the
detector's focal grid (checked against a 2N-point transform of the fine grid), its
derivative and adjoint are those of its frame (finite differences, the adjoint
identity), it sees waffle where the detector grid does not, and NOPE on it runs in the
loop and refuses bad input."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core

from fwfs_rt.reconstructors.subpixel import SubpixelModel, SubpixelNope
from fwfs_rt.sim.loop import SUBPIXEL_M, LoopConfig, LoopSystem, Telescope


@pytest.fixture(scope="module")
def system():
    return LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))


@pytest.fixture(scope="module")
def model(system):
    return SubpixelModel(system.model, system.dm, m=2)


def test_spectrum_is_the_fine_transform_at_the_base_band(system, model):
    """U(k) = m^-2 sum_ab ramp_ab(k) F(u_ab)(k) is the 2N-point DFT of the fine field at
    the detector grid's frequencies k (FFT order, index k mod 2N), referred to the pixel
    centres: the fine pixel j sits at j/2 - 1/4 detector pixels, so a factor
    exp(+2 pi i (ky + kx) / (4N)) moves the transform's origin there. Two ways of summing
    the same float64 products: they agree to ~1e-16 of the spectrum's scale."""
    N = system.model.N
    c = 0.7 * np.random.default_rng(0).normal(size=system.dm.actuators)
    u = model.chi * np.exp(-1j * model._phase(c))
    U = model._spectrum(u)
    k = (np.fft.fftfreq(N) * N).astype(int)
    big = np.fft.fft2(u)[np.ix_(k % (2 * N), k % (2 * N))]
    ky, kx = np.meshgrid(k, k, indexing="ij")
    ref = big * np.exp(2j * np.pi * (ky + kx) / (4 * N)) / 4
    np.testing.assert_allclose(U, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    # and the frame is that field through the detector grid's masks
    masks, weights = system.model.mask_set
    frame = sum(w * np.abs(np.fft.ifft2(np.fft.ifftshift(m) * ref)) ** 2 for m, w in zip(masks, weights))
    np.testing.assert_allclose(model.frame(c), frame, rtol=0, atol=1e-13 * frame.max())


def test_derivative_and_adjoint(system, model):
    """Central differences of the frame at step e: truncation ~ e^2 |F'''| / 6 (phases of
    order 1: ~1e-10 relative at e = 1e-5) plus rounding ~ 1e-16 |F| / e (~1e-11): the
    derivative agrees to 1e-7 relative with two decades to spare. The adjoint identity
    <r, F' h> = <F'^* r, h> holds to float64 rounding of the sums (1e-12 relative)."""
    rng = np.random.default_rng(1)
    c = 0.6 * rng.normal(size=system.dm.actuators)
    h = rng.normal(size=system.dm.actuators)
    r = rng.normal(size=(system.model.N,) * 2)
    model.set_point(c)
    d, g = model.derivative(h), model.adjoint(r)
    e = 1e-5
    fd = (model.frame(c + e * h) - model.frame(c - e * h)) / (2 * e)
    assert np.linalg.norm(fd - d) <= 1e-7 * np.linalg.norm(d)
    model.set_point(c)
    np.testing.assert_allclose(np.sum(r * d), g @ h, rtol=1e-12)


def test_sees_waffle(system, model):
    """A waffle of the mirror (checkerboard commands) is zero at every detector pixel's
    centre (the mean of its four corners), so the detector model's push-pull response to
    it is nothing but its second-order frame change (~0), while the truth responds; the
    sub-pixel model's response is of the truth's size (measured at this scale: 0.9 of it,
    the detector model's ~1e-13 of it)."""
    n1 = system.dm.n + 1
    waffle = ((-1.0) ** np.add.outer(np.arange(n1), np.arange(n1))).ravel()[system.dm.active.ravel()]
    a = 0.01

    def response(frame):
        p, m = frame(a * waffle), frame(-a * waffle)
        return np.linalg.norm(p / p.sum() - m / m.sum()) / (2 * a)

    truth = response(system.instrument_frame)
    detector = response(lambda c: system.model.intensity(system.dm.phase(c)))
    subpixel = response(model.frame)
    assert detector < 1e-3 * truth
    assert 0.5 * truth < subpixel < 2 * truth


def test_nope_in_the_loop(system):
    rec = system.reconstructor("mvm+nope", model="subpixel", iterations=10, prior=0.01)
    assert isinstance(rec, SubpixelNope) and rec.m == SUBPIXEL_M
    assert LoopConfig(model="subpixel").model == "subpixel"
    # on the truth's noise-free frame of a mirror shape, 10 iterations from the seed
    # reduce the model's frame residual (its mismatch with the truth, ~11 % of the frame
    # at this small scale, stays: 0.424 -> 0.413 measured)
    c = 0.3 * np.random.default_rng(1).normal(size=system.dm.actuators)
    frame = system.instrument_frame(c)
    out = rec.reconstruct(frame)
    seed = rec.seed.reconstruct(frame)
    scaled = frame * rec._flux / frame.sum()
    assert np.linalg.norm(rec.model_frame(out) - scaled) < np.linalg.norm(rec.model_frame(seed) - scaled)
    # on the model's own frame the same 10 iterations (no prior) fit it: measured 0.029 ->
    # 0.012, a factor 2.4; steepest descent on a well-posed fit must at least halve it
    free = SubpixelNope(rec.seed, iterations=10)
    own = free.model_frame(c)
    x, status, done = free.iterate(own, seed, seed)
    assert (status, done) == ("completed", 10)
    assert np.linalg.norm(free.model_frame(x) - own) < 0.5 * np.linalg.norm(free.model_frame(seed) - own)
    assert np.all(np.isfinite(out)) and rec.last_status == "completed" and rec.last_iterations == 10
    # frames without finite, positive flux are refused (by the seed, as OversampledNope's)
    bad = frame.copy()
    bad[0, 0] = np.nan
    for f in (bad, np.zeros_like(frame)):
        with pytest.raises(ValueError, match="frame"):
            rec.reconstruct(f)


def test_save_load(system, tmp_path):
    rec = system.reconstructor("mvm+nope", model="subpixel", iterations=3, prior=0.03)
    rec.save(tmp_path / "s.npz")
    back = SubpixelNope.load(tmp_path / "s.npz", system.model, system.dm)
    frame = system.instrument_frame(0.2 * np.ones(system.dm.actuators))
    np.testing.assert_array_equal(back.reconstruct(frame), rec.reconstruct(frame))
    assert (back.m, back.iterations, back.prior) == (2, 3, 0.03)


def test_bad_input(system):
    seed = system.linear("mvm", 3e-2)
    with pytest.raises(ValueError, match="seed"):
        SubpixelNope(object())
    with pytest.raises(ValueError, match="m"):
        SubpixelNope(seed, m=0)
    with pytest.raises(ValueError, match="iterations"):
        SubpixelNope(seed, iterations=0)
    with pytest.raises(ValueError, match="prior"):
        SubpixelNope(seed, prior=-1.0)
    rec = SubpixelNope(seed, iterations=2)
    with pytest.raises(ValueError, match="commands"):
        rec.model_frame(np.zeros(3))
    with pytest.raises(ValueError, match="start"):
        rec.reconstruct(system.instrument_frame(np.zeros(system.dm.actuators)), start=np.zeros(3))
    with pytest.raises(ValueError, match="warm_after"):
        system.reconstructor("mvm+nope", model="subpixel", engine="python", warm_after=5)
    with pytest.raises(ValueError, match="model"):
        LoopConfig(model="subpixels")


@pytest.mark.parametrize("dtype, frame_tol, tol", [("float64", 1e-13, 1e-12), ("float32", 2e-6, 2e-5)])
def test_core_equals_the_reference(system, dtype, frame_tol, tol):
    """The real-time form (fwfs/subpixel_model.hpp) against the NumPy reference: the same
    sums in another order. float64: frames, derivative and adjoint to ~1e-16 relative
    (measured 4-8e-16; bounds 1e-13 / 1e-12); 8 NOPE iterations with the prior amplify a
    perturbation by at most a few per step (measured 3e-16 of the commands' scale; bound
    1e-10). float32: eps = 6e-8 times the few-term sums and the transforms' log2 N
    stages: measured 1.7-3e-7 for the frame and its derivative and adjoint (bounds 2e-6,
    2e-5); the iterates to 1e-3 as fine2's float32 test (measured 9e-8)."""
    seed = system.linear("mvm", 3e-2)
    ref = SubpixelNope(seed, iterations=8, prior=0.3)
    core = SubpixelNope(seed, iterations=8, prior=0.3, dtype=dtype)
    assert core._core.prior_weight == pytest.approx(ref.mu, rel=1e-12)
    rng = np.random.default_rng(2)
    na, N = system.dm.actuators, system.model.N
    c = 0.6 * rng.normal(size=na)
    f0 = ref.model_frame(c)
    np.testing.assert_allclose(core.model_frame(c), f0, rtol=0, atol=frame_tol * np.abs(f0).max())
    h, r = rng.normal(size=na), rng.normal(size=(N, N))
    ref.model.set_point(c)
    d0, g0 = ref.model.derivative(h), ref.model.adjoint(r)
    T = np.dtype(dtype)
    d1, g1 = np.empty((N, N), T), np.empty(na, T)
    core._core.set_prior_centre(c.astype(T))          # the prior's gradient is 0 at its centre
    norm2 = core._core.derivative(c.astype(T), h.astype(T), d1)
    core._core.adjoint(c.astype(T), r.astype(T), g1)
    assert np.linalg.norm(d1 - d0) <= tol * np.linalg.norm(d0)
    assert np.linalg.norm(g1 - g0) <= tol * np.linalg.norm(g0)
    assert norm2 == pytest.approx(np.sum(d0 ** 2) + ref.mu * np.sum((ref._L @ h) ** 2), rel=10 * tol)
    # away from the centre, with no residual taken first: the adjoint subtracts the prior's
    # gradient at the commands given, mu L^T L (c - c0)
    c0 = 0.6 * rng.normal(size=na)
    core._core.set_prior_centre(c0.astype(T))
    core._core.adjoint(c.astype(T), r.astype(T), g1)
    g2 = g0 - ref.mu * (ref._LtL @ (c - c0))
    assert np.linalg.norm(g1 - g2) <= tol * np.linalg.norm(g2)
    frame = system.instrument_frame(0.3 * rng.normal(size=na))
    a, b = ref.reconstruct(frame), core.reconstruct(frame)
    assert ref.last_status == core.last_status == "completed"
    np.testing.assert_allclose(b, a, rtol=0, atol=(1e-10 if dtype == "float64" else 1e-3) * np.abs(a).max())


def test_core_bad_input(system):
    from fwfs_rt import _core

    seed = system.linear("mvm", 3e-2)
    with pytest.raises(ValueError, match="dtype"):
        SubpixelNope(seed, dtype="int8")
    rec = SubpixelNope(seed, iterations=2, dtype="float32")
    with pytest.raises(ValueError, match="fine_pupil"):      # not the fine grid's size
        _core.SubpixelNopeF32(rec._core_dm._core, rec._core_sensor._core, 2,
                              np.ones((3, 3), np.float32), 0.0, 2)
    with pytest.raises(ValueError, match="mirror"):          # a mirror not on m times the sensor's grid
        _core.SubpixelNopeF32(rec._core_dm._core, rec._core_sensor._core, 3,
                              np.ascontiguousarray(rec.model.chi, np.float32), 0.0, 2)
    with pytest.raises(ValueError, match="prior"):
        _core.SubpixelNopeF32(rec._core_dm._core, rec._core_sensor._core, 2,
                              np.ascontiguousarray(rec.model.chi, np.float32), -1.0, 2)
    with pytest.raises(ValueError, match="commands"):
        rec.model_frame(np.zeros(3))


def test_fixed_step(system):
    """``step=omega`` replaces steepest descent's step by omega. One iteration from the
    seed (x0 = c0: no extrapolation, the prior's gradient 0 at its centre) is exactly
    ``c0 + omega F'(c0)^* (s - F(c0))`` on the NumPy reference; the steepest step there is
    ``||g||^2 / ||F' g||^2`` (measured ~5 on these frames), so a step of 1.0 gives another
    point. Over 6 iterations with the prior, the C++ core's fixed step (fwfs::Nope's
    StepRule::Fixed) agrees with the reference: float64 to ~1e-15 per operation amplified
    by a few per iteration (bound 1e-10, as the steepest test above); float32 to eps ~6e-8
    times the transforms' sums and that amplification (bound 1e-3, as above)."""
    seed = system.linear("mvm", 3e-2)
    rng = np.random.default_rng(4)
    frame = system.instrument_frame(0.3 * rng.normal(size=system.dm.actuators))
    one = SubpixelNope(seed, iterations=1, prior=0.1, step=1.0)
    c0 = seed.reconstruct(frame)
    s = frame * one._flux / frame.sum()
    g = one.model.adjoint(s - one.model.set_point(c0))
    np.testing.assert_allclose(one.reconstruct(frame), c0 + 1.0 * g, rtol=0, atol=1e-12 * np.abs(c0).max())
    steep = SubpixelNope(seed, iterations=1, prior=0.1).reconstruct(frame)
    assert np.linalg.norm(steep - (c0 + g)) > 0.1 * np.linalg.norm(g)
    ref = SubpixelNope(seed, iterations=6, prior=0.1, step=2.0)
    a = ref.reconstruct(frame)
    assert ref.last_status == "completed" and ref.last_iterations == 6
    for dtype, tol in (("float64", 1e-10), ("float32", 1e-3)):
        core = SubpixelNope(seed, iterations=6, prior=0.1, step=2.0, dtype=dtype)
        assert core._core.prior_weight > 0
        b = core.reconstruct(frame)
        assert core.last_status == "completed" and core.last_iterations == 6
        np.testing.assert_allclose(b, a, rtol=0, atol=tol * np.abs(a).max())
    # a non-finite update (here a NaN gradient, put in by hand) stops the reference's
    # iteration with its last finite iterate: the seed, at the first iteration (the core's
    # update guard, shared by both step rules, in tests/test_taichi.py)
    rec = SubpixelNope(seed, iterations=3, step=2.0)
    rec.model.adjoint = lambda r: np.full(system.dm.actuators, np.nan)
    out = rec.reconstruct(frame)
    assert (rec.last_status, rec.last_iterations) == ("non_finite_step", 0)
    np.testing.assert_allclose(out, c0, rtol=0, atol=1e-6 * np.abs(c0).max())
    for bad in (0.0, -1.0, np.nan, np.inf, "fixed", True, None):
        with pytest.raises(ValueError, match="step"):
            SubpixelNope(seed, step=bad)


def test_fixed_step_in_the_loop(system, tmp_path):
    """LoopConfig(nope_step=omega) reaches the command-space models; None (the default)
    leaves them on steepest descent, bit for bit the reconstructor made without it."""
    import fwfs_rt.sim.loop as loop
    from fwfs_rt.reconstructors import OversampledNope

    frame = system.instrument_frame(0.2 * np.random.default_rng(6).normal(size=system.dm.actuators))
    for model, cls in (("subpixel", SubpixelNope), ("fine2", OversampledNope)):
        plain = system.reconstructor("mvm+nope", model=model, iterations=4, prior=0.01)
        default = system.reconstructor("mvm+nope", model=model, iterations=4, prior=0.01, nope_step=None)
        fixed = system.reconstructor("mvm+nope", model=model, iterations=4, prior=0.01, nope_step=2.38)
        assert isinstance(fixed, cls) and fixed.step == 2.38 and plain.step == default.step == "steepest"
        np.testing.assert_array_equal(default.reconstruct(frame), plain.reconstruct(frame))
        assert not np.array_equal(fixed.reconstruct(frame), plain.reconstruct(frame))
        fixed.save(tmp_path / f"{model}.npz")
        back = cls.load(tmp_path / f"{model}.npz", system.model, system.dm)
        assert back.step == 2.38
        np.testing.assert_array_equal(back.reconstruct(frame), fixed.reconstruct(frame))
    assert loop.LoopConfig().nope_step is None
    kw = dict(steps=6, settle=2, iterations=3, prior=0.01, model="subpixel")
    a = loop.closed_loop(system=system, reconstructor="mvm+nope", **kw)
    b = loop.closed_loop(system=system, reconstructor="mvm+nope", nope_step=None, **kw)
    c = loop.closed_loop(system=system, reconstructor="mvm+nope", nope_step=2.38, **kw)
    np.testing.assert_array_equal(a.residual_rms, b.residual_rms)
    assert not np.array_equal(a.residual_rms, c.residual_rms)
    # refused by name: not a positive finite number, or a model whose NOPE has no step rule
    for bad in (0.0, -2.0, np.nan, "2.38"):
        with pytest.raises(ValueError, match="nope_step"):
            LoopConfig(model="subpixel", nope_step=bad)
    with pytest.raises(ValueError, match="nope_step"):
        LoopConfig(model="detector", nope_step=2.38)
    with pytest.raises(ValueError, match="nope_step"):
        system.reconstructor("mvm", model="subpixel", nope_step=2.38)
    with pytest.raises(ValueError, match="nope_step"):
        system.reconstructor("mvm+nope", model="calibrated", nope_step=2.38)


@pytest.mark.parametrize("masks, separable", [
    (lambda n: fwfs_rt.masks.pyramid(n, n // 4), True),             # exp(2 pi i a (|kx| + |ky|) / n)
    (lambda n: fwfs_rt.masks.n_sided_pyramid(n, 3, n / 4), False),  # a 3-sided pyramid is not separable
    (lambda n: fwfs_rt.masks.cone(n, n / 4), False),                # nor is the cone
])
def test_both_core_paths_equal_the_reference(masks, separable):
    """The core's separable 1-D passes (one channel, M = a b^T: the pyramid) and its 2-D
    transforms (any other mask) evaluate the reference's operator: frame, derivative and
    adjoint in float64 to ~1e-16 relative (the same sums in another order; the separable
    path's factors of the stored mask add ~n eps_64 of the sampled phase's own rounding,
    fine_model.hpp: measured ~6e-16 / 2e-15 relative; bounds 1e-13 / 1e-12 as
    test_core_equals_the_reference argues)."""
    N, D = 16, 8
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, masks(N), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil, dtype="float64")
    ref = SubpixelModel(sensor, dm, m=2)
    fine_dm = fwfs_rt.FriedDM(D, ref.chi, active=dm.active, dtype="float64")
    core = _core.SubpixelNopeF64(fine_dm._core, sensor._core, 2, np.ascontiguousarray(ref.chi), 0.0, 5)
    assert core.separable is separable
    rng = np.random.default_rng(5)
    c, h, r = 0.6 * rng.normal(size=dm.actuators), rng.normal(size=dm.actuators), rng.normal(size=(N, N))
    f0 = ref.frame(c)
    f1 = np.empty((N, N))
    core.frame(c, f1)
    np.testing.assert_allclose(f1, f0, rtol=0, atol=1e-13 * np.abs(f0).max())
    ref.set_point(c)
    d0, g0 = ref.derivative(h), ref.adjoint(r)
    d1, g1 = np.empty((N, N)), np.empty(dm.actuators)
    norm2 = core.derivative(c, h, d1)
    core.adjoint(c, r, g1)
    assert np.linalg.norm(d1 - d0) <= 1e-12 * np.linalg.norm(d0)
    assert np.linalg.norm(g1 - g0) <= 1e-12 * np.linalg.norm(g0)
    assert norm2 == pytest.approx(np.sum(d0 ** 2), rel=1e-11)


def test_core_fixed_step():
    """The core's fixed-step option (no step derivative) on the sub-pixel model: from the
    model's own frame of a mirror shape, 20 fixed steps of a size below 2 / ||F'||^2
    (here 0.3 of the steepest descent's first step, which is 1 / the local curvature
    along the gradient) reduce the residual (measured 0.66 -> 0.07; bound: half), and a
    non-positive step is refused."""
    from fwfs_rt.sim.loop import LoopSystem, Telescope

    system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))
    ref = SubpixelNope(system.linear("mvm", 3e-2), iterations=2, dtype="float64")
    args = (ref._core_dm._core, ref._core_sensor._core, 2, np.ascontiguousarray(ref.model.chi), 0.0)
    steep = _core.SubpixelNopeF64(*args, 1)
    na, N = system.dm.actuators, system.model.N
    c = 0.3 * np.random.default_rng(6).normal(size=na)
    frame = np.empty((N, N))
    steep.frame(c, frame)
    c0 = np.zeros(na)
    # the steepest-descent step at the start: ||g||^2 / ||F' g||^2
    r = np.empty((N, N))
    steep.frame(c0, r)
    g = np.empty(na)
    steep.adjoint(c0, frame - r, g)
    d = np.empty((N, N))
    omega = 0.3 * float(g @ g) / steep.derivative(c0, g, d)
    fixed = _core.SubpixelNopeF64(*args, 20, step="fixed", fixed_step=omega)
    out = np.empty(na)
    _, status, norms = fixed.reconstruct(frame, c0, out, None)
    assert status == "completed" and norms[-1] < 0.5 * norms[0]
    with pytest.raises(ValueError, match="fixed_step"):
        _core.SubpixelNopeF64(*args, 20, step="fixed", fixed_step=0.0)
