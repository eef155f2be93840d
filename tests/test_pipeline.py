"""The real-time pipeline (fwfs/pipeline.hpp, fwfs_rt.Pipeline) against the Python
composition it replaces — preprocessing, the seed, NOPE, the regularised commands fit and
the integrator written with numpy, scipy and fwfs_rt.Nope — in float64 to 1e-10 and in
float32 to its precision; refused frames change nothing; bad pixels, background, flat
field and saturation; telemetry; reconfiguration from another thread; bad arguments."""

import threading

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import factorized

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase

N, D = 48, 12


@pytest.fixture(scope="module")
def parts():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, 12), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    mvm = fwfs_rt.MVM(sensor, dm)
    phases = [dm.phase(dm.fit(von_karman_phase(N, D, rms=r, seed=s) * (pupil > 0)))
              for s, r in ((1, 0.8), (2, 0.5), (3, 1.1), (4, 0.3))]
    frames = [sensor.intensity(p) for p in phases]
    return sensor, dm, mvm, frames


class Composition:
    """The chain in Python, float64: c0 = R (s / sum s - reference); NOPE from H c0 on the
    frame scaled to the model's flux; c = c0 + (H^T H + mu L^T L + eps I)^-1 H^T (d - mean d);
    u = clip((1 - leak) u + gain c)."""

    def __init__(self, sensor, dm, mvm, iterations, prior, gain, leak, clip):
        self.sensor, self.dm, self.mvm = sensor, dm, mvm
        self.nope = fwfs_rt.Nope(sensor, iterations=iterations) if iterations else None
        H = dm.influence_matrix()
        HtH = (H.T @ H).tocsc()
        L = dm.laplacian_sparse()
        LtL = (L.T @ L).tocsc()
        mu = prior * HtH.diagonal().sum() / LtL.diagonal().sum()
        eps = max(dm.regularisation, 1e-9) * HtH.diagonal().mean()
        self.solve = factorized((HtH + mu * LtL + eps * sp.identity(H.shape[1], format="csc")).tocsc())
        self.H, self.on = H, dm.pupil > 0
        self.gain, self.leak, self.clip = gain, leak, clip
        self.u = np.zeros(dm.actuators)

    def step(self, frame):
        s = frame / frame.sum()
        c0 = self.mvm.R @ (s.ravel() - self.mvm.reference)
        c = c0
        if self.nope is not None:
            phi0 = self.dm.phase(c0)
            res = self.nope.reconstruct(self.nope.normalise(frame), phi0=phi0)
            d = (res.phase - phi0)[self.on]
            c = c0 + self.solve(self.H.T @ (d - d.mean()))
        u = (1 - self.leak) * self.u + self.gain * c
        self.scale = np.max(np.abs(u))       # before clipping: the size rounding scales with
        self.u = np.clip(u, -self.clip, self.clip) if self.clip else u
        return self.u.copy()


@pytest.mark.parametrize("iterations, prior, gain, leak, clip", [
    (0, 0.3, 0.5, 0.0, None), (5, 0.3, 0.4, 0.05, None), (3, 0.0, 0.7, 0.0, 0.02)])
def test_float64_equals_the_python_composition(parts, iterations, prior, gain, leak, clip):
    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=iterations, prior=prior, gain=gain,
                            leak=leak, clip=clip, dtype="float64")
    ref = Composition(sensor, dm, mvm, iterations, prior, gain, leak, clip)
    for k, frame in enumerate(frames * 2):
        got = pipe.process(frame)
        want = ref.step(frame)
        assert got.status == "ok" and got.nope_iterations == iterations
        # double precision throughout, the same operators in another order: ~1e-14
        # relative per frame; 1e-10 leaves room for the solver's different factorisation
        # and the unregularised fit (prior 0) amplifying the waffle mode's rounding
        np.testing.assert_allclose(got.commands, want, rtol=0, atol=1e-10 * ref.scale)
        if clip:
            assert np.max(np.abs(got.commands)) <= clip


def test_float32_to_its_precision(parts):
    sensor, dm, mvm, frames = parts
    p64 = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=5, dtype="float64")
    p32 = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=5, dtype="float32")
    for frame in frames:
        a, b = p64.process(frame).commands, p32.process(frame).commands
        assert b.dtype == np.float32
        # ~6e-8 per operation, through 5 NOPE iterations (each ~10 FFTs and a step) and
        # the fit: measured ~1e-5 of the largest command
        assert np.max(np.abs(a - b)) < 1e-4 * np.max(np.abs(a))


def test_fit_precisions(parts):
    # the commands fit's solve in double, in float32, and in float32 with one step of
    # iterative refinement in double, inside a float64 pipeline so that the fit is the
    # only difference (gain 1, leak 1: the commands are the frame's reconstruction c;
    # the seed's c0 from a pipeline without NOPE). A backward-stable solve of the normal
    # equations has a relative error (2-norm, of the increment c - c0) of a few cond x eps
    # (tests/cpp commands_fit_agrees: 1.5-3e-7 in float32 at cond ~20; here cond 20,
    # measured 3e-7 - 1.4e-6 after 3 NOPE iterations): the bound 10 cond eps_32 = 2.4e-5.
    # One refinement step squares the float32 solve's relative error (~1e-12) and adds the
    # double residual's rounding (cond eps_64): measured 2-7e-14, bound 1e-10.
    sensor, dm, mvm, frames = parts
    H = dm.influence_matrix()
    HtH, L = (H.T @ H).toarray(), dm.laplacian_sparse().toarray()
    LtL = L.T @ L
    mu = 0.3 * np.trace(HtH) / np.trace(LtL)
    eig = np.linalg.eigvalsh(HtH + mu * LtL + max(dm.regularisation, 1e-9) * np.trace(HtH) / len(HtH) * np.eye(len(HtH)))
    cond = eig[-1] / eig[0]
    kw = dict(seed=mvm, gain=1.0, leak=1.0, prior=0.3, dtype="float64")
    seed = fwfs_rt.Pipeline(sensor, dm, iterations=0, **kw)
    pipes = {p: fwfs_rt.Pipeline(sensor, dm, iterations=3, fit_precision=p, **kw)
             for p in fwfs_rt.Pipeline.FIT_PRECISIONS}
    assert pipes["float"].fit_precision == "float" and seed.fit_precision == "auto"
    eps32 = np.finfo(np.float32).eps
    for frame in frames:
        c0 = seed.process(frame).commands
        c = {p: pipe.process(frame).commands for p, pipe in pipes.items()}
        x = np.linalg.norm(c["double"] - c0)
        assert np.linalg.norm(c["float"] - c["double"]) <= 10 * cond * eps32 * x
        assert np.linalg.norm(c["float"] - c["double"]) > 0           # a float32 solve indeed
        assert np.linalg.norm(c["float-refined"] - c["double"]) <= 1e-10 * x
        np.testing.assert_array_equal(c["auto"], c["double"])         # a float64 pipeline's own
    with pytest.raises(ValueError, match="fit_precision"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, fit_precision="half")


def test_pcured_seed_equals_the_core_pcured(parts):
    sensor, dm, _, frames = parts
    pc = fwfs_rt.PCuReD(sensor, dm, training=3, photons=None)
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=pc, iterations=0, gain=1.0, dtype="float64")
    core = fwfs_rt._core.PCuReDF64(pc.n, [int(v) for v in pc._valid.ravel()],
                                   [int(v) for v in pc._grid_index], list(pc.taps_x), list(pc.taps_y), pc.domains)
    for frame in frames:
        sx, sy = sensor.slopes(frame)
        want = np.empty(dm.actuators)
        core.reconstruct(sx - pc.reference[0], sy - pc.reference[1], want)
        got = pipe.process(frame).commands
        pipe.reset()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))


@pytest.mark.parametrize("width", [0, 1])
def test_row_global_pcured_seed_equals_the_reconstructor(parts, width, tmp_path):
    """A row-global PCuReD seeds the pipeline with its operators packed (the calibration's
    form). float64: the pipeline's packed operators are the dense ones the core is given,
    applied in the same order to slopes computed from the same frame, so the commands
    agree to the slopes' rounding (~1e-16 relative through a linear map of a few hundred
    terms: asserted 1e-12, as the taps seed above). float32: the Python reconstructor
    (its float32 core) against the float32 pipeline, both rounding the slopes and ~2 (2w +
    1) n = 72 products per difference to float (~1e-7 each): asserted 1e-5 of the largest
    command. Through the calibration file (version 3) the pipeline is rebuilt bit for bit."""
    sensor, dm, _, frames = parts
    rows = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=width, training=150, photons=None)
    p64 = fwfs_rt.Pipeline(sensor, dm, seed=rows, iterations=0, gain=1.0, dtype="float64")
    p32 = fwfs_rt.Pipeline(sensor, dm, seed=rows, iterations=0, gain=1.0, dtype="float32")
    core = fwfs_rt._core.PCuReDF64(rows.n, [int(v) for v in rows._valid.ravel()],
                                   [int(v) for v in rows._grid_index], [1.0], [1.0], rows.domains)
    core.set_row_operators(rows.wx, rows.wy)
    cal = p32.calibration
    assert cal["row_width"] == width and cal["row_x"].size == cal["row_y"].size > 0
    path = tmp_path / "rows.fits"
    p32.save(path)
    back = fwfs_rt.Pipeline.load(path)
    for frame in frames:
        sx, sy = sensor.slopes(frame)
        want = np.empty(dm.actuators)
        assert core.reconstruct(sx - rows.reference[0], sy - rows.reference[1], want) == "ok"
        scale = np.max(np.abs(want))
        np.testing.assert_allclose(p64.process(frame).commands, want, rtol=0, atol=1e-12 * scale)
        got32 = p32.process(frame).commands
        np.testing.assert_allclose(got32, rows.reconstruct(frame), rtol=0, atol=1e-5 * scale)
        assert np.array_equal(back.process(frame).commands, got32)
        for p in (p64, p32, back):
            p.reset()
    # the same statuses: a non-finite frame is refused and changes nothing
    bad = frames[0].copy()
    bad[N // 2, N // 2 + 3] = np.nan
    before = p32.process(frames[1]).commands.copy()
    assert p32.process(bad).status == "non_finite_frame"
    assert np.array_equal(p32.commands, before)


def test_preprocessing(parts):
    sensor, dm, mvm, frames = parts
    rng = np.random.default_rng(5)
    flat = 0.8 + 0.4 * rng.random((N, N))
    background = 0.01 * rng.random((N, N))
    bad = np.zeros((N, N), bool)
    bad[[5, 20, 30], [7, 22, 35]] = True
    kw = dict(seed=mvm, iterations=3, gain=1.0, dtype="float64")
    plain = fwfs_rt.Pipeline(sensor, dm, **kw)
    pre = fwfs_rt.Pipeline(sensor, dm, background=background, flat=flat, **kw)
    for frame in frames[:2]:
        # the detector's gain and background undone: the same commands to rounding
        np.testing.assert_allclose(pre.process(frame * flat + background).commands,
                                   plain.process(frame).commands, rtol=1e-9, atol=1e-12)
    # a bad pixel's value does not matter at all (NaN included)
    a = fwfs_rt.Pipeline(sensor, dm, bad_pixels=bad, **kw)
    b = fwfs_rt.Pipeline(sensor, dm, bad_pixels=bad, **kw)
    f1, f2 = frames[0].copy(), frames[0].copy()
    f1[bad], f2[bad] = np.nan, 1e9
    r1, r2 = a.process(f1), b.process(f2)
    assert r1.status == r2.status == "ok"
    np.testing.assert_array_equal(r1.commands, r2.commands)
    # and costs little accuracy: 3 bad pixels of 4096 move the commands by ~1 %
    ref = fwfs_rt.Pipeline(sensor, dm, **kw).process(frames[0]).commands
    assert np.linalg.norm(r1.commands - ref) < 0.05 * np.linalg.norm(ref), \
        np.linalg.norm(r1.commands - ref) / np.linalg.norm(ref)


def test_refused_frames_change_nothing(parts):
    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=2, saturation=0.05, max_saturated=0.01,
                            dtype="float64")
    twin = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=2, saturation=0.05, max_saturated=0.01,
                            dtype="float64")
    first = pipe.process(frames[0]).commands.copy()
    twin.process(frames[0])
    nan = frames[1].copy()
    nan[24, 10] = np.nan
    hot = frames[1].copy()
    hot[:10, :] = 1.0                      # 480 pixels at the saturation level
    for bad, status in ((nan, "non_finite_frame"), (np.zeros((N, N)), "no_flux"), (-frames[1], "no_flux"),
                        (hot, "saturated")):
        res = pipe.process(bad)
        assert res.status == status and res.refused
        np.testing.assert_array_equal(res.commands, first)   # the last commands, held
    # the integrator and every other state were left alone: the next frame gives what the
    # twin, which never saw the refused frames, gives
    np.testing.assert_array_equal(pipe.process(frames[1]).commands, twin.process(frames[1]).commands)


def test_telemetry(parts):
    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=2, telemetry=4, telemetry_frames=True)
    outs = [pipe.process(f).commands.copy() for f in frames[:3]]
    pipe.process(np.zeros((N, N)))
    t = pipe.drain_telemetry()
    assert list(t["frame"]) == [0, 1, 2, 3] and t["dropped"] == 0
    assert [fwfs_rt.pipeline.STATUSES[s] for s in t["status"]] == ["ok", "ok", "ok", "no_flux"]
    np.testing.assert_array_equal(t["commands"][:3], np.stack(outs))
    np.testing.assert_array_equal(t["frames"][0], frames[0].astype(np.float32))
    assert t["ns"].shape == (4, len(fwfs_rt.pipeline.STAGES)) and np.all(t["ns"][:3, -1] > 0)
    assert np.all(t["nope_iterations"][:3] == 2) and np.all(t["residual_last"][:3] < t["residual_first"][:3])
    for f in frames + frames:              # 8 frames into a ring of 4, nobody reading
        pipe.process(f)
    t = pipe.drain_telemetry()
    assert len(t["frame"]) == 4 and t["dropped"] == 4 and list(t["frame"]) == [4, 5, 6, 7]


def test_reconfigure_from_another_thread(parts):
    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=3)
    statuses, stop = [], threading.Event()

    def loop():
        k = 0
        while not stop.is_set() or k < 20:
            statuses.append(pipe.process(frames[k % 4]).status)
            k += 1

    worker = threading.Thread(target=loop)
    worker.start()
    try:
        seen = []
        for it in (0, 2, 1):
            assert pipe.reconfigure(iterations=it)
            while pipe._core.pending:        # the loop takes it at its next frame
                pass
            seen.append(it)
    finally:
        stop.set()
        worker.join()
    assert pipe.collect() in (0, 1)
    assert set(statuses) == {"ok"} and seen == [0, 2, 1]
    assert pipe.process(frames[0]).nope_iterations == 1 and pipe.iterations == 1
    with pytest.raises(ValueError, match="gain: not an option"):
        pipe.reconfigure(gain=0.1)
    pipe.set_controller(gain=0.1, leak=0.2)
    assert pipe.controller() == {"gain": pytest.approx(0.1), "leak": pytest.approx(0.2), "clip": 0.0}


def test_time_calls_and_bad_arguments(parts):
    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=1)
    ns = pipe.time_calls(frames[0], 5)
    assert ns.dtype == np.int64 and ns.shape == (5,) and np.all(ns > 0)
    assert np.all(pipe.commands == 0)      # time_calls resets the integrator
    for frame, msg in ((np.zeros((N, N + 1)), "frame"), (np.zeros((N, N), complex), "frame")):
        with pytest.raises(ValueError, match=msg):
            pipe.process(frame)
    with pytest.raises(ValueError, match="out"):
        pipe.process(frames[0], out=np.empty(dm.actuators, np.float64))
    with pytest.raises(ValueError, match="seed"):
        fwfs_rt.Pipeline(sensor, dm, seed="lqg")
    with pytest.raises(ValueError, match="flat"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, flat=np.zeros((N, N)))
    with pytest.raises(ValueError, match="bad_pixels"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, bad_pixels=np.ones((N, 2), bool))
    with pytest.raises(ValueError, match="bad_pixels: every pixel"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, bad_pixels=np.ones((N, N), bool))
    with pytest.raises(ValueError, match="gain"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, gain=-1)
    with pytest.raises(ValueError, match="seed"):
        fwfs_rt.Pipeline(sensor, fwfs_rt.FriedDM(D // 2, sensor.pupil), seed=mvm)


def test_telemetry_recorder_and_command(parts, tmp_path, capsys):
    import fwfs_rt.cli
    from fwfs_rt.telemetry import TelemetryRecorder, read_telemetry

    sensor, dm, mvm, frames = parts
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=2, telemetry=64)
    path = tmp_path / "run.fwtel"
    outs = []
    with TelemetryRecorder(pipe, path, period=0.001) as rec:   # drains while the loop runs
        for k in range(300):
            outs.append(pipe.process(frames[k % 4] if k % 50 != 49 else np.zeros((N, N))).commands.copy())
    tel = read_telemetry(path)
    assert rec.records == len(tel["frame"]) == 300 - tel["dropped"]
    kept = tel["frame"].astype(int)
    np.testing.assert_array_equal(tel["commands"], np.stack(outs)[kept])
    assert np.sum(tel["status"] == 3) == np.sum((kept % 50) == 49)       # the refused frames, "no_flux"
    assert fwfs_rt.cli.main(["telemetry", str(path), "--output", str(tmp_path / "out")]) == 0
    text = capsys.readouterr().out
    assert "records" in text and "| total |" in text and "no_flux" in text
    assert (tmp_path / "out" / "telemetry.png").stat().st_size > 5000
    (tmp_path / "junk.fwtel").write_bytes(b"not telemetry")
    with pytest.raises(SystemExit):
        fwfs_rt.cli.main(["telemetry", str(tmp_path / "junk.fwtel"), "--output", str(tmp_path)])
    # a recording cut short (no end line) still reads up to its last whole record
    data = path.read_bytes()
    cut = tmp_path / "cut.fwtel"
    cut.write_bytes(data[: len(data) // 2])
    part = read_telemetry(cut)
    assert part["dropped"] is None and 0 < len(part["frame"]) < len(tel["frame"])


@pytest.mark.parametrize("seed", ["mvm", "mvm-slopes", "pcured"])
def test_save_and_load_give_the_same_pipeline(parts, tmp_path, seed):
    sensor, dm, mvm, frames = parts
    bad = np.zeros((N, N), bool)
    bad[3, 4] = True
    s = {"mvm": mvm, "mvm-slopes": "mvm-slopes", "pcured": fwfs_rt.PCuReD(sensor, dm, training=2)}[seed]
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=s, iterations=2, gain=0.4, leak=0.01, clip=5.0,
                            background=np.full((N, N), 1e-4), bad_pixels=bad, saturation=10.0)
    path = tmp_path / "pipeline.fits"
    pipe.save(path)
    again = fwfs_rt.Pipeline.load(path)
    assert repr(again) == repr(pipe) and again.controller() == pipe.controller()
    for frame in frames:
        np.testing.assert_array_equal(again.process(frame).commands, pipe.process(frame).commands)
    with pytest.raises(FileExistsError, match="overwrite"):
        pipe.save(path)                    # no silent overwrite
    pipe.save(path, overwrite=True)


def test_loss_of_lock_resets_the_integrator(parts):
    sensor, dm, mvm, frames = parts
    on = sensor.pupil > 0
    weak = [sensor.intensity(0.1 * von_karman_phase(N, D, rms=1.0, seed=s) * on) for s in range(10, 14)]
    strong = sensor.intensity(dm.phase(dm.fit(von_karman_phase(N, D, rms=3.0, seed=20) * on)))
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=0, gain=0.2, lock_factor=4.0, lock_frames=3,
                            lock_memory=8, dtype="float64")
    statuses = [pipe.process(weak[k % 4]).status for k in range(12)]   # the running level: weak frames
    assert set(statuses) == {"ok"}
    statuses = [pipe.process(strong).status for _ in range(3)]
    # the reconstruction of the strong frame is > 4x the running level: the third such
    # frame in a row is a loss of lock, and the integrator restarts from 0
    assert statuses == ["ok", "ok", "lock_reset"], statuses
    assert np.all(pipe.commands == 0) and pipe.process(weak[0]).status == "ok"
    # off (the default), the same frames just integrate
    plain = fwfs_rt.Pipeline(sensor, dm, seed=mvm, iterations=0, gain=0.2, dtype="float64")
    assert {plain.process(f).status for f in weak * 3 + [strong] * 3} == {"ok"}
    with pytest.raises(ValueError, match="lock_factor"):
        fwfs_rt.Pipeline(sensor, dm, seed=mvm, lock_factor=0.5)
