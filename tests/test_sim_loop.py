"""Short, small closed loops: they converge, the long-exposure Strehl agrees with the
Marechal estimate where both are valid, the paper's claims (sec. 4.2) hold in shape on
paired seeds, and the commands write their outputs."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.e2e import MVM_PER_R0, model_calibrated, per_r0, quick_config, run_e2e, write_outputs
from fwfs_rt.sim.loop import PAPER_RECONSTRUCTORS, LoopSystem, Telescope, closed_loop, fft_size

SMALL = Telescope(diameter=4.0, subapertures=8, os=4)


def test_short_loop_converges_and_strehl_matches_marechal():
    res = closed_loop(telescope=SMALL, steps=80, settle=30, seed=2)
    tail = res.residual_rms[-30:].mean()
    # measured: the loop leaves 0.078 of the open-loop rms (0.30 rad, K band); one seed,
    # so the bounds leave about 2x (0.15) and 1.5x (0.45 rad) for other screen draws
    assert tail < 0.15 * res.open_loop_rms[-30:].mean(), (tail, res.open_loop_rms.mean())
    assert tail < 0.45
    # residual variance ~0.1 rad^2: the Marechal approximation holds; measured Strehl
    # 0.903 against Marechal 0.900 (the long exposure also carries slow wander)
    assert abs(res.strehl - res.marechal) < 0.02, (res.strehl, res.marechal)
    assert set(res.seconds) == {"atmosphere", "truth sensor", "reconstruction", "mirror", "science"}
    assert np.all(np.isfinite(res.short_strehl)) and res.short_strehl.max() <= 1.0 + 1e-9
    assert res.nope is None


def test_paired_runs_repeat_and_nope_reports_its_work():
    system = LoopSystem(SMALL)
    atm = system.atmosphere(0.15, seed=4)
    kw = dict(steps=30, settle=10, seed=4, sensing=0.7e-6)
    a = closed_loop(system, "mvm+nope", atmosphere=atm.copy(), iterations=4, **kw)
    b = closed_loop(system, "mvm+nope", atmosphere=atm.copy(), iterations=4, **kw)
    # same seed, same atmosphere copy: the same turbulence and noise draws, bit for bit
    np.testing.assert_array_equal(a.residual_rms, b.residual_rms)
    # the paper's reconstructors run through the float32 real-time pipeline
    assert a.parameters["engine"] == "pipeline"
    assert a.nope["iterations_mean"] == 4 and a.nope["statuses"] == {"ok": 30}
    assert set(a.nope["seconds_per_step"]) == {"preprocess", "seed", "nope", "fit", "control"}
    # the Python reconstructors (float64 NOPE, the loop integrating) give the same loop to
    # float32 rounding, compounded over 30 closed-loop steps
    py = closed_loop(system, system.reconstructor("mvm+nope", iterations=4, engine="python"),
                     atmosphere=atm.copy(), **kw)
    assert py.nope["statuses"] == {"completed": 30}
    np.testing.assert_allclose(py.residual_rms, a.residual_rms, rtol=1e-3)
    c = closed_loop(system, "mvm", atmosphere=atm.copy(), **kw)
    np.testing.assert_array_equal(a.open_loop_rms, c.open_loop_rms)
    with pytest.raises(ValueError, match="reconstructor"):
        closed_loop(system, "lqg", steps=2, settle=0)
    with pytest.raises(ValueError, match="telescope"):
        closed_loop(system, telescope=SMALL, steps=2, settle=0)
    with pytest.raises(ValueError, match="atmosphere"):
        closed_loop(system, atmosphere=fwfs_rt.sim.atmosphere.FrozenFlowAtmosphere(16, 0.1, 0.15),
                    steps=2, settle=0)


def test_other_catalogue_sensors_close_the_loop():
    # the MVM takes any sensor: a cone (full-frame signal) closes the loop like the pyramid
    # measured residual / open loop: cone 0.20, slopes MVM 0.17
    res = closed_loop(LoopSystem(SMALL, sensor="cone"), "mvm", steps=60, settle=20, seed=3)
    assert res.residual_rms[-20:].mean() < 0.3 * res.open_loop_rms[-20:].mean()
    assert res.parameters["sensor"] == "cone"
    with pytest.raises(ValueError, match="sensor"):
        LoopSystem(SMALL, sensor="shack_hartmann")
    slopes = closed_loop(LoopSystem(SMALL, mvm_signal="slopes"), "mvm", steps=60, settle=20, seed=3)
    assert slopes.residual_rms[-20:].mean() < 0.25 * slopes.open_loop_rms[-20:].mean()
    assert slopes.parameters["mvm_signal"] == "slopes"
    with pytest.raises(ValueError, match="mvm_signal"):
        LoopSystem(SMALL, mvm_signal="pixels")
    with pytest.raises(ValueError):            # PCuReD needs separated pupil images
        LoopSystem(SMALL, sensor="cone").reconstructor("pcured")


def test_telescope_presets_and_fft_sizes():
    assert [fft_size(n) for n in (1, 11, 16, 37, 74, 148, 740)] == [1, 12, 16, 40, 75, 150, 750]
    elt = Telescope.elt()
    assert (elt.diameter, elt.subapertures, elt.N, elt.os) == (37.0, 74, 160, 5)
    assert fft_size(elt.N * elt.os) == elt.N * elt.os            # an FFT-friendly fine grid
    default = Telescope()
    assert default.N == 32 and abs(default.pitch - 0.5) < 1e-12   # the paper's ~0.5 m pitch
    with pytest.raises(ValueError, match="grid"):
        Telescope(subapertures=16, grid=20)


@pytest.fixture(scope="module")
def e2e():
    # the paper's setup: its four reconstructors calibrated on the detector model, fixed
    # grids; two r0 of the paper, both bands, 2 seeds, 4 m / 8 x 8 / os = 4, 120-step loops
    return run_e2e(quick_config(r0s=(0.234, 0.097), workers=1, reconstructors=PAPER_RECONSTRUCTORS,
                                calibration="model", model_calibrated=(), retune_per_r0=("mvm",),
                                expansions=0))


def test_e2e_loops_converge(e2e):
    # every loop closes where the pyramid stays near its linear range (K sensing, or the
    # weakest turbulence); R sensing at 9.7 cm is the regime where the linear loops do not
    # (paper sec. 4.2), checked by the claims test below; measured: at most 0.33 of the
    # open-loop rms over these 32 loops
    for r in e2e.runs:
        if r["band"] == "K" or r["r0"] > 0.2:
            assert r["residual_rms"] < 0.45 * r["open_loop_rms"], r
    assert {r["reconstructor"] for r in e2e.runs} == {"mvm", MVM_PER_R0, "pcured", "pcured+nope", "mvm+nope"}
    assert len(e2e.runs) == 2 * 2 * 2 * 5


#: Seeds run past the table's (1, 2) for the paired claims at R band, 9.7 cm: 12 in all.
EXTRA_SEEDS = tuple(range(3, 13))


@pytest.fixture(scope="module")
def r97(e2e):
    """K-band Strehl at R sensing, 9.7 cm, of the MVM, MVM+NOPE and the MVM with its
    per-r0 gain on the table's seeds and EXTRA_SEEDS: each extra loop is its row's seed-1
    table task (the same tuned parameters, steps and noise) with another seed, run in
    this process on the fixture's system (fwfs_rt.sim.e2e's work unit). Name -> array in
    seed order. Cost: one atmosphere per seed (most of it) and three short loops."""
    from fwfs_rt.sim.e2e import _run

    rows = {"mvm": "mvm", "mvm+nope": "mvm+nope", MVM_PER_R0: "mvm"}     # row -> reconstructor
    results = ("strehl", "marechal", "residual_rms", "open_loop_rms", "seconds", "nope", "og_updates")
    first = {r["reconstructor"]: r for r in e2e.runs
             if r["band"] == "R" and r["r0"] == 0.097 and r["seed"] == e2e.config.seeds[0]}
    out = {row: list(e2e.strehl("R", 0.097, row)) for row in rows}
    for seed in EXTRA_SEEDS:
        for row, kind in rows.items():
            task = {k: v for k, v in first[row].items() if k not in results}
            out[row].append(_run(e2e.config.telescope, dict(task, seed=seed, reconstructor=kind))["strehl"])
    return {row: np.array(v) for row, v in out.items()}


def paired(a, b):
    """The mean paired difference a - b over seeds and its standard error."""
    d = a - b
    return d.mean(), d.std(ddof=1) / np.sqrt(d.size)


def test_e2e_shows_the_papers_claims(e2e, r97):
    # R band, 9.7 cm, paired over 12 seeds (same turbulence and noise for every row of a
    # seed; seeds independent). Per seed these short loops in the pyramid's non-linear
    # regime scatter widely: MVM+NOPE - MVM measured -0.07..+0.35 (seeds 1-16), and
    # rounding-level changes elsewhere move a single loop by 0.1, so no per-seed claim
    # holds; the seed mean does. Criterion: mean > K * standard error, K = 2: for 11
    # degrees of freedom a one-sided paired t-test at about 3.5 % (t_0.95 = 1.80,
    # t_0.975 = 2.20), on seeds the tuning never saw.
    # MVM+NOPE beats the MVM tuned at 15.7 cm: measured +0.125, standard error 0.036
    # (t = 3.5; seeds 1-16: +0.139, t = 4.5). Without NOPE's iterations (the pipeline's
    # iterations forced to 0: the MVM seed alone at NOPE's tuned gain) the row is the
    # MVM's, every difference 0: the claim fails, as it must (checked by that mutation of
    # LoopSystem.reconstructor; the whole test's cost: 12 atmospheres and 36 short loops
    # beyond the table, about as much as the e2e fixture itself).
    K = 2.0
    mean, se = paired(r97["mvm+nope"], r97["mvm"])
    assert mean > K * se, (mean, se, r97["mvm+nope"] - r97["mvm"])
    # ... and on average it is not below the MVM with its gain retuned at 9.7 cm: measured
    # +0.058, standard error 0.027 (t = 2.1; seeds 1-16: +0.070, t = 2.65; with 300-step
    # loops, seeds 3-10: +0.023, t = 0.7). That is too weak for "beats" at K = 2 (a claim
    # 0.1 standard error past its threshold would flip with the rounding noted above), so
    # the criterion is the mean's sign (K = 0, measured 2.1 standard errors above it);
    # with NOPE's iterations forced to 0 the row is the MVM at the lower gain, measured
    # -0.068 (t = -4.4) below the retuned MVM: it fails.
    mean, se = paired(r97["mvm+nope"], r97[MVM_PER_R0])
    assert mean > 0, (mean, se, r97["mvm+nope"] - r97[MVM_PER_R0])
    # PCuReD+NOPE beats PCuReD on every table seed (measured +0.34..+0.35)
    gain = e2e.strehl("R", 0.097, "pcured+nope") - e2e.strehl("R", 0.097, "pcured")
    assert np.all(gain > 0.2), gain
    # the gain grows as r0 falls
    def mean_gain(r0):
        return np.mean(e2e.strehl("R", r0, "mvm+nope") - e2e.strehl("R", r0, "mvm"))
    assert mean_gain(0.097) > 3 * mean_gain(0.234)     # measured 0.146 against 0.029
    # K band: the MVM is good, NOPE adds next to nothing: within 0.03 in Strehl of the
    # MVM (measured -0.014..-0.023 on this small telescope), against a gain of several
    # tenths at R band and 9.7 cm
    for r0 in (0.234, 0.097):
        d = e2e.strehl("K", r0, "mvm+nope") - e2e.strehl("K", r0, "mvm")
        assert np.all(np.abs(d) < 0.03), (r0, d)


def test_e2e_outputs(e2e, tmp_path):
    paths = write_outputs(e2e, tmp_path)
    names = {p.name for p in paths}
    assert names == {"e2e.csv", "e2e_table.md", "e2e.json", "e2e.png"}
    import csv
    import json

    with open(tmp_path / "e2e.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(e2e.runs) and {"band", "r0", "seed", "strehl"} <= set(rows[0])
    data = json.loads((tmp_path / "e2e.json").read_text())
    assert set(data["tuned"]) == {"K", "R"} and "gain" in data["tuned"]["R"]["mvm+nope"]
    table = (tmp_path / "e2e_table.md").read_text()
    table = table.split("\n\n")[0]
    assert table.count("\n") == 1 + 2 * 2 * 5 and "paired diff" in table
    assert (tmp_path / "e2e.png").stat().st_size > 10000


def test_fine_mirror_takes_the_reconstructors_actuators(pupil):
    coarse = fwfs_rt.FriedDM(16, pupil)
    fine = fwfs_rt.FriedDM(16, fwfs_rt.disc_pupil(256, 64), active=coarse.active)
    assert fine.actuators == coarse.actuators
    assert np.array_equal(fine.active, coarse.active)


def test_loop_command_writes_json_and_plot(tmp_path, capsys):
    import json

    import fwfs_rt.cli

    config = tmp_path / "loop.json"
    config.write_text(json.dumps({"subapertures": 8, "diameter": 4.0, "os": 4, "steps": 30, "settle": 10}))
    assert fwfs_rt.cli.main(["loop", "--config", str(config), "--reconstructor", "pcured",
                             "--output", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "long-exposure Strehl" in out
    data = json.loads((tmp_path / "out" / "loop.json").read_text())
    assert data["parameters"]["reconstructor"] == "pcured" and data["parameters"]["telescope"]["subapertures"] == 8
    assert 0 < data["strehl"] <= 1 and len(data["residual_rms_rad"]) == 30
    assert (tmp_path / "out" / "loop.png").stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"colour": "blue"}))
    with pytest.raises(SystemExit) as exc:
        fwfs_rt.cli.main(["loop", "--config", str(bad), "--output", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        fwfs_rt.cli.main(["loop", "--steps", "1", "--output", str(tmp_path)])


def test_loop_command_runs_nope_and_checks_its_options(tmp_path, capsys):
    import fwfs_rt.cli

    out = tmp_path / "nope"
    assert fwfs_rt.cli.main(["loop", "--subapertures", "8", "--diameter", "4", "--os", "2", "--steps", "20",
                             "--settle", "5", "--band", "R", "--reconstructor", "pcured+nope",
                             "--iterations", "3", "--layers", "1", "--output", str(out)]) == 0
    text = capsys.readouterr().out
    assert "of which NOPE" in text and "time per step" in text
    for bad in (["--layers", "4"], ["--iterations", "0"], ["--prior", "-1"], ["--grid", "10"]):
        with pytest.raises(SystemExit) as exc:
            fwfs_rt.cli.main(["loop", "--output", str(tmp_path), *bad])
        assert exc.value.code == 2
    with pytest.raises(SystemExit):
        fwfs_rt.cli.main(["e2e", "--seeds", "0", "--output", str(tmp_path)])


def test_oversampled_nope_removes_the_model_mismatch():
    # frames of the truth optics (noise-free) for a 1 rad rms mirror shape: NOPE on the
    # detector-sampled model is limited by its mismatch (measured 0.41 relative error
    # with the prior), NOPE in command space on the truth's own oversampling converges
    # towards the truth (measured 0.075 after 30 iterations; noise-free and seeded, so
    # the bound 0.1 only leaves room for rounding and a change of the plans)
    from fwfs_rt.sim.atmosphere import von_karman_phase
    from fwfs_rt.reconstructors import OversampledNope

    system = LoopSystem(SMALL)
    mvm = system.linear("mvm")
    on, dm = system.on, system.dm_fine
    c_true = dm.fit(von_karman_phase(on.shape[0], 32, rms=1.0, seed=3) * on)
    frame = system.truth.clean_frame(dm.phase(c_true))

    def error(c):
        return np.std(dm.phase(c - c_true)[on]) / np.std(dm.phase(c_true)[on])

    fine = OversampledNope(mvm, system.masks, m=SMALL.os, iterations=30)
    e_fine = error(fine.reconstruct(frame))
    e_model = error(fwfs_rt.NopeReconstructor(mvm, iterations=30, prior=0.3).reconstruct(frame))
    assert fine.last_status == "completed" and fine.last_iterations == 30
    assert e_fine < 0.1 and e_fine < 0.25 * e_model, (e_fine, e_model)
    bad = frame.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="frame"):     # the MVM seed rejects it first
        fine.reconstruct(bad)


def test_warm_restart_follows_the_mirror():
    # a frozen atmosphere (no wind), noise-free: from the 5th frame NOPE starts from the
    # previous estimate moved by the mirror, and the loop ends where the seeded one does
    from fwfs_rt.sim.atmosphere import Layer
    from fwfs_rt.sim.loop import WarmRestart

    system = LoopSystem(SMALL)
    atm = system.atmosphere(0.5, layers=[Layer(1.0, 0.0, 0.0)], seed=5)
    kw = dict(steps=40, settle=20, seed=5, photons=None, iterations=5, prior=0.3, gain=0.3)
    seeded = closed_loop(system, "mvm+nope", atmosphere=atm.copy(), **kw)
    warm = closed_loop(system, "mvm+nope", atmosphere=atm.copy(), warm_after=5, **kw)
    assert seeded.nope["starts"] == {"seed": 40}
    assert warm.nope["starts"] == {"seed": 5, "warm": 35} and warm.parameters["warm_after"] == 5
    # measured: equal Strehl to 1e-6 (a frozen, noise-free atmosphere: both starts lead to
    # the same fixed point), residual 0.27 of the open loop
    assert abs(warm.strehl - seeded.strehl) < 1e-3, (warm.strehl, seeded.strehl)
    assert warm.residual_rms[-10:].mean() < 0.35 * warm.open_loop_rms[-10:].mean()
    # the former form, a reconstructor carrying warm_after, still works and warns
    with pytest.warns(DeprecationWarning, match="warm_after"):
        recon = system.reconstructor("mvm+nope", iterations=5, prior=0.3, warm_after=5)
    again = closed_loop(system, recon, atmosphere=atm.copy(), **kw)
    assert again.nope["starts"] == warm.nope["starts"] and again.strehl == warm.strehl
    w = WarmRestart(recon, 1)
    w.state = np.zeros((system.model.N,) * 2)
    with pytest.raises(ValueError, match="delta_commands"):
        w.mirror_moved(np.zeros(3))
    with pytest.raises(ValueError, match="warm_after"):
        closed_loop(system, "mvm+nope", warm_after=0)
    with pytest.raises(ValueError, match="gains: not a loop parameter"):
        closed_loop(system, "mvm", gains=0.3)


def test_e2e_config_checks():
    from fwfs_rt.sim.e2e import E2EConfig

    with pytest.raises(ValueError, match="retune_per_r0"):
        E2EConfig(reconstructors=("mvm",), retune_per_r0=("mvm+nope",))
    with pytest.raises(ValueError, match="tuning_seed"):
        E2EConfig(seeds=(0, 1), tuning_seed=0)
    with pytest.raises(ValueError, match="reconstructors"):
        E2EConfig(reconstructors=("mvm+nope",))          # without its linear seed
    with pytest.raises(ValueError, match="bands"):
        E2EConfig(bands=("J",))


def test_e2e_command_writes_its_outputs(tmp_path, capsys):
    import fwfs_rt.cli

    out = tmp_path / "e2e"
    assert fwfs_rt.cli.main(["e2e", "--quick", "--seeds", "1", "--bands", "R", "--r0s", "0.097",
                             "--workers", "1", "--output", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| R | 9.7 | mvm+nope |" in text and "tuned:" in text
    assert sorted(p.name for p in out.iterdir()) == ["e2e.csv", "e2e.json", "e2e.png", "e2e_table.md"]
    with pytest.raises(SystemExit) as exc:
        fwfs_rt.cli.main(["e2e", "--r0s", "5", "--output", str(tmp_path)])
    assert exc.value.code == 2


def test_e2e_instrument_calibration_og_and_interior_tuning(tmp_path):
    # the fair baselines: instrument calibration, the model-calibrated MVM as its own
    # row, the OG-compensated MVM, grids that grow past an edge optimum
    cfg = quick_config(reconstructors=("mvm", "mvm-og"), bands=("R",), r0s=(0.157,), seeds=(1,), workers=1,
                       gains=(0.2, 0.3), r0_gains=(0.3, 0.45), regularisations=(3e-3, 1e-2), expansions=2,
                       tuning_steps=230, tuning_settle=100, steps=230, settle=100)
    res = run_e2e(cfg)
    names = {r["reconstructor"] for r in res.runs}
    assert names == {"mvm", model_calibrated("mvm"), MVM_PER_R0, "mvm-og", per_r0("mvm-og")}
    assert {r["calibration"] for r in res.runs if r["reconstructor"] == model_calibrated("mvm")} == {"model"}
    assert {r["calibration"] for r in res.runs if r["reconstructor"] != model_calibrated("mvm")} == {"instrument"}
    # every chosen value is interior to the values tried, or flagged as on an edge
    for name, p in res.tuned["R"].items():
        for param in ("gain", "regularisation"):
            tried = sorted({r[param] for r in res.tuning_runs if r["reconstructor"] == name
                            and not r.get("per_r0")})
            on_edge = p[param] in (tried[0], tried[-1])
            assert on_edge == (param in p["edge"]), (name, param, p, tried)
    # the grids grew: the gains tried go past the initial two
    assert any(len({r["gain"] for r in res.tuning_runs if r["reconstructor"] == n}) > 2 for n in res.tuned["R"])
    # mvm-og estimated its gains in the table's loops (every 100 frames)
    og = [r for r in res.runs if r["reconstructor"] == "mvm-og"]
    assert og and all(len(r["og_updates"]) == 2 for r in og)
    table = res.table()
    assert "Tuned values" in table and "| R | mvm-og |" in table and "MVM-OG" in table
    write_outputs(res, tmp_path)
