"""The stopping-index table and iterations="auto" (fwfs_rt.stopping, fwfs_rt.studies.stopping;
docs/spec.md section 4.9)."""

import json
import math

import numpy as np
import pytest

from fwfs_rt import Pipeline, Sensor
from fwfs_rt.mirror import FriedDM
from fwfs_rt.pupil import disc_pupil
from fwfs_rt.stopping import AutoIterations, SeeingEstimator, StoppingTable, pol_coefficient, pol_variance


def _table(tolerance=0.01):
    """A synthetic table: K band, two fluxes, three r0; the stopping index falls with r0."""
    strehl = {  # (photons, r0) -> {iterations: Strehl}
        (1e4, 0.1): {0: 0.50, 2: 0.60, 5: 0.70, 10: 0.705},   # best 10, stop 5 (within 0.01)
        (1e4, 0.15): {0: 0.80, 2: 0.86, 5: 0.861, 10: 0.85},  # best 5, stop 2
        (1e4, 0.2): {0: 0.900, 2: 0.895, 5: 0.89, 10: 0.88},  # best 0, stop 0
        (1e3, 0.1): {0: 0.40, 2: 0.45, 5: 0.44, 10: 0.43},    # best 2, stop 2
        (1e3, 0.2): {0: 0.80, 2: 0.79, 5: 0.78, 10: 0.70},
    }
    rows = [dict(band="K", r0=r0, photons=ph, iterations=k, prior=0.1, strehl=s)
            for (ph, r0), d in strehl.items() for k, s in d.items()]
    return StoppingTable(rows, tolerance=tolerance)


def test_table_stopping_index_and_pick():
    t = _table()
    by = {(c["photons"], c["r0"]): c for c in t.conditions}
    assert by[(1e4, 0.1)]["best_iterations"] == 10 and by[(1e4, 0.1)]["stopping_iterations"] == 5
    assert by[(1e4, 0.15)]["best_iterations"] == 5 and by[(1e4, 0.15)]["stopping_iterations"] == 2
    assert by[(1e4, 0.2)]["stopping_iterations"] == 0
    assert _table(tolerance=0.0).conditions[0]["stopping_iterations"] in (2, 10)
    # at a tabulated r0: the table's count; between: interpolated in log r0, rounded
    assert t.pick("K", 0.1, 1e4) == (5, 0.1)
    assert t.pick("K", 0.15, 1e4)[0] == 2
    k = t.pick("K", math.sqrt(0.1 * 0.15), 1e4)[0]          # half-way in log r0 between 5 and 2
    assert k == round(3.5 + 1e-9) or k == 4
    # clamped outside the table; the nearest flux in log (3e3 is nearer 1e3 than 1e4)
    assert t.pick("K", 0.05, 1e4)[0] == 5 and t.pick("K", 0.5, 1e4)[0] == 0
    assert t.pick("K", 0.1, 2e3)[0] == 2 and t.pick("K", 0.1, 5e3)[0] == 5
    with pytest.raises(ValueError, match="band"):
        t.pick("R", 0.1, 1e4)
    with pytest.raises(ValueError, match="r0"):
        t.pick("K", -0.1, 1e4)
    with pytest.raises(ValueError, match="rows"):
        StoppingTable([{"band": "K"}])


def test_table_round_trip(tmp_path):
    t = _table()
    t.save(tmp_path / "s.json")
    u = StoppingTable.load(tmp_path / "s.json")
    assert u.conditions == t.conditions and u.tolerance == t.tolerance
    (tmp_path / "bad.json").write_text(json.dumps({"x": 1}))
    with pytest.raises(ValueError, match="path"):
        StoppingTable.load(tmp_path / "bad.json")


def test_pol_coefficient_limits():
    # Kolmogorov limit (fine pitch, huge L0): Noll's 1.03 D^(5/3), less the outer scale's
    # correction ~ (D / L0)^(1/3) = 2 % at L0 = 1e6 m
    k = pol_coefficient(8.0, 0.005, L0=1e6) / 8.0 ** (5 / 3)
    assert 1.03 * (1 - 0.05) < k < 1.03
    # a finite outer scale and the mirror's cut-off only remove variance
    assert pol_coefficient(8.0, 0.5, 25.0) < pol_coefficient(8.0, 0.005, 25.0) < pol_coefficient(8.0, 0.005, 1e6)
    assert pol_variance(0.1, 500e-9, 8.0, 0.5) == pytest.approx(pol_coefficient(8.0, 0.5) * 0.1 ** (-5 / 3))
    with pytest.raises(ValueError, match="pitch"):
        pol_coefficient(8.0, 0.0)


def test_seeing_estimator_recovers_r0_on_open_loop_phases():
    """Independent von Karman screens at r0 on the detector grid, fitted by the mirror (the
    commands an RTC's pseudo-open loop holds), averaged by the estimator (memory and window
    long enough to hold them all).

    Tolerance on r0 (r0 ~ variance^(-3/5), so relative errors scale by 3/5): the
    statistical error of the mean variance of M screens, 3 standard errors measured from
    the screens themselves, plus the screen generator's own bias (aotools' statistics
    measured within -7..+12 % of von Karman in variance, tests/test_atmosphere.py), plus
    the square cut-off's approximation of the Fried mirror's fit (the fit's transfer is
    not a sharp square: bounded by 5 % in variance, the change of K when f_c moves by
    +-5 %). Measured at M = 200 with the 16-subaperture pupil: -6 % (r0 0.2 and 0.1 m)."""
    from fwfs_rt.sim.atmosphere import von_karman_phase

    n, N, D, lam, r0, M = 8, 16, 4.0, 2.2e-6, 0.12, 120
    pupil = disc_pupil(N, n)
    dm = FriedDM(n, pupil)
    est = SeeingEstimator(dm, D, lam, window=M, memory=10 ** 9, r0=0.5)
    r0_lam = r0 * (lam / 500e-9) ** 1.2
    v = []
    for i in range(M):
        c = dm.fit(von_karman_phase(N, n, telescope_diameter=D, r0=r0_lam, L0=25.0, seed=100 + i))
        v.append(est.variance(c))
        renewed = est.add(c)
        assert renewed == (i == M - 1)
    v = np.array(v)
    stat = 3 * v.std(ddof=1) / v.mean() / math.sqrt(M)
    cut = pol_coefficient(D, D / n * 1.05) / pol_coefficient(D, D / n)
    tol = 0.6 * (stat + 0.12 + abs(1 - cut))
    assert est.r0 == pytest.approx(r0, rel=tol)
    assert 0.05 < tol < 0.3                                 # the argument holds at this M
    assert est.estimates == [est.r0]
    # the inversion is exact
    assert est.r0_from_variance(pol_variance(0.07, lam, D, D / n)) == pytest.approx(0.07, rel=1e-12)


def _pipeline_auto(table, window=5, r0=0.15):
    N, n = 16, 8
    pupil = disc_pupil(N, n)
    from fwfs_rt.masks import pyramid

    sensor = Sensor(pupil, pyramid(N, N // 4), dtype="float64", planner="estimate")
    dm = FriedDM(n, pupil)
    pipe = Pipeline(sensor, dm, seed="mvm", iterations="auto", gain=0.5,
                    auto=dict(table=table, band="K", photons=1e4, diameter=4.0, wavelength=2.2e-6,
                              window=window, r0=r0))
    return pipe, sensor, dm


def test_pipeline_auto_picks_the_tables_count():
    """Frames of random mirror shapes into an integrating pipeline: its POL commands grow as
    the integrator accumulates, so the estimate falls window after window (from ~3 m to ~1
    m here); a table over that range (1, 2, 4 m -> 7, 3, 1 iterations) makes the count
    change. Every renewed estimate's count is the table's pick, and the C++ chain runs
    exactly that count from the next frame on."""
    t = StoppingTable([dict(band="K", r0=r0, photons=1e4, iterations=k, prior=0.1, strehl=1.0)
                       for r0, k in ((1.0, 7), (2.0, 3), (4.0, 1))])
    pipe, sensor, dm = _pipeline_auto(t, window=5, r0=4.0)
    assert pipe.iterations == t.pick("K", 4.0, 1e4)[0] == 1        # the initial guess's count
    rng = np.random.default_rng(3)
    used, expected = [], 1
    for i in range(40):
        frame = sensor.intensity(dm.phase(0.3 * rng.standard_normal(dm.actuators)))
        res = pipe.process(frame)
        assert res.status == "ok"
        used.append(res.nope_iterations)
        assert res.nope_iterations == expected          # the count chosen up to the last frame
        if i % 5 == 4:                                  # a window ends: a new estimate and pick
            expected = t.pick("K", pipe.auto.seeing.r0, 1e4)[0]
        assert pipe.iterations == expected
    assert len(set(used)) >= 3
    assert len(pipe.auto.seeing.estimates) == 8
    assert [h["iterations"] for h in pipe.auto.history] == \
        [t.pick("K", h["r0"], 1e4)[0] for h in pipe.auto.history]
    with pytest.raises(ValueError, match="auto"):
        Pipeline(sensor, dm, seed="mvm", iterations=3, auto=dict(table=t))
    with pytest.raises(ValueError, match="auto"):
        Pipeline(sensor, dm, seed="mvm", iterations="auto", auto=dict(table=t, bogus=1))
    with pytest.raises(ValueError, match="band"):
        Pipeline(sensor, dm, seed="mvm", iterations="auto",
                 auto=dict(table=t, band="R", photons=1e4, diameter=4.0, wavelength=2.2e-6))


def test_pipeline_auto_follows_the_seeing():
    """POL commands of a stronger turbulence give a smaller r0 and the count of that r0.
    Fed directly (the observer's arithmetic: reconstruction + applied), the estimator's r0
    follows the variance as variance^(-3/5)."""
    t = _table()
    pipe, sensor, dm = _pipeline_auto(t, window=1, r0=0.2)
    auto = pipe.auto
    c = np.random.default_rng(0).standard_normal(dm.actuators)
    assert auto.observe(c, np.zeros_like(c)) is not None
    r_a = auto.seeing.r0
    auto.seeing.reset()
    auto.observe(2 * c, 2 * c)               # 4 x the amplitude: 16 x the variance
    assert auto.seeing.r0 == pytest.approx(r_a * 16 ** -0.6, rel=1e-9)
    assert auto.choice() == t.pick("K", auto.seeing.r0, 1e4)


def test_nope_reconstructor_auto_sets_its_count():
    from fwfs_rt.masks import pyramid
    from fwfs_rt.reconstructors import MVM, NopeReconstructor

    N, n = 16, 8
    pupil = disc_pupil(N, n)
    sensor = Sensor(pupil, pyramid(N, N // 4), dtype="float64", planner="estimate")
    dm = FriedDM(n, pupil)
    t = _table()
    rec = NopeReconstructor(MVM(sensor, dm), iterations="auto",
                            auto=dict(table=t, band="K", photons=1e4, diameter=4.0, wavelength=2.2e-6,
                                      window=3, r0=0.2))
    assert rec.iterations == 0
    rng = np.random.default_rng(1)
    for i in range(6):
        frame = sensor.intensity(dm.phase(0.3 * rng.standard_normal(dm.actuators)))
        c = rec.reconstruct(frame, applied=np.zeros(dm.actuators))
        assert np.all(np.isfinite(c))
    assert len(rec.auto.history) == 2
    assert rec.iterations == rec.auto.history[-1]["iterations"] == t.pick("K", rec.auto.seeing.r0, 1e4)[0]
    with pytest.raises(ValueError, match="applied"):
        rec.reconstruct(frame, applied=np.zeros(3))


def test_sweep_stopping_command(tmp_path, capsys):
    """The quick sweep from the command line: its files, the table it writes loads back,
    and every condition's stopping index is a swept count no larger than the best."""
    import fwfs_rt.cli

    assert fwfs_rt.cli.main(["sweep", "stopping", "--quick", "--workers", "1", "--output", str(tmp_path)]) == 0
    for name in ("stopping.csv", "stopping.json", "stopping.md", "stopping.png"):
        assert (tmp_path / name).stat().st_size > 0
    t = StoppingTable.load(tmp_path / "stopping.json")
    assert len(t.conditions) == 2
    for c in t.conditions:
        assert c["stopping_iterations"] in (0, 2, 5) and c["stopping_iterations"] <= c["best_iterations"]
        assert c["stopping_strehl"] >= c["best_strehl"] - t.tolerance
    md = (tmp_path / "stopping.md").read_text()
    assert "fwfs-rt sweep stopping --quick" in md and "auto" in md
    d = json.loads((tmp_path / "stopping.json").read_text())
    assert len(d["runs"]) == 12 and {r["mode"] for r in d["auto_runs"]} == {"fixed", "auto"}
    assert all(r["picks"] for r in d["auto_runs"] if r["mode"] == "auto")


@pytest.mark.parametrize("argv, what", [(["--iterations", "-1"], "--iterations"), (["--r0s", "0"], "--r0s"),
                                        (["--workers", "0"], "--workers"), (["--tolerance", "2"], "--tolerance")])
def test_sweep_stopping_bad_arguments(argv, what, capsys):
    import fwfs_rt.cli

    with pytest.raises(SystemExit) as e:
        fwfs_rt.cli.main(["sweep", "stopping", "--quick"] + argv)
    assert e.value.code == 2
    assert what in capsys.readouterr().err


def test_closed_loop_feeds_an_auto_nope_reconstructor():
    """closed_loop passes the applied commands to an iterations="auto" reconstructor: one
    estimate per window, each a plausible r0 (30 frames from a closing loop at 12 cm; one
    aperture's variance scatters by tens of percent frame to frame, so only a factor-3
    band is asserted), and the count the loop ran is the table's last pick."""
    from fwfs_rt.reconstructors import NopeReconstructor
    from fwfs_rt.sim.loop import LoopSystem, Telescope, closed_loop

    system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))
    t = _table()
    rec = NopeReconstructor(system.linear("mvm"), iterations="auto",
                            auto=dict(table=t, band="K", photons=1e4, diameter=4.0, wavelength=2.2e-6,
                                      window=10, r0=0.2))
    res = closed_loop(system, rec, r0=0.12, steps=30, settle=10, seed=1, gain=0.4)
    assert len(rec.auto.history) == 3
    assert all(0.04 < h["r0"] < 0.36 for h in rec.auto.history)
    assert rec.iterations == t.pick("K", rec.auto.history[-1]["r0"], 1e4)[0]
    assert np.isfinite(res.strehl)
