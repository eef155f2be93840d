"""fwfs-rt e2e --elt: the paper's scale reaches the experiment (its loops are hours: the
run itself is replaced here; bench/elt_cost.py measures what it costs)."""

import pytest

import fwfs_rt.cli
import fwfs_rt.sim.e2e as e2e
from fwfs_rt.sim.loop import Telescope


class _Stop(Exception):
    pass


def test_e2e_elt_runs_the_paper_scale(monkeypatch):
    seen = {}

    def fake(config, progress=False, scheduler=None):
        seen.update(config=config, scheduler=scheduler)
        raise _Stop

    monkeypatch.setattr(e2e, "run_e2e", fake)
    with pytest.raises(_Stop):
        fwfs_rt.cli.main(["e2e", "--elt", "--bands", "R", "--r0s", "0.139", "0.097", "--seeds", "1",
                          "--steps", "100", "--scheduler", "tcp://127.0.0.1:8786"])
    cfg = seen["config"]
    assert cfg.telescope == Telescope.elt()
    assert (cfg.telescope.diameter, cfg.telescope.subapertures, cfg.telescope.N, cfg.telescope.os) == (37.0, 74, 160, 5)
    assert cfg.bands == ("R",) and cfg.r0s == (0.139, 0.097) and cfg.steps == 100 and cfg.seeds == (1,)
    assert seen["scheduler"] == "tcp://127.0.0.1:8786"
    # the ELT runs' affordable parts: one shared calibration, the fast screens
    assert cfg.screens == "fft" and cfg.calibration_cache.endswith("calibration")
    with pytest.raises(_Stop):
        fwfs_rt.cli.main(["e2e", "--quick", "--calibration-cache", "/tmp/somewhere"])
    assert seen["config"].screens == "infinite" and seen["config"].calibration_cache == "/tmp/somewhere"


def test_e2e_elt_refuses_quick(capsys):
    with pytest.raises(SystemExit) as e:
        fwfs_rt.cli.main(["e2e", "--elt", "--quick"])
    assert e.value.code == 2
    assert "--elt" in capsys.readouterr().err


# ---- the calibration once per configuration, the fast atmosphere (what makes --elt affordable)

def test_cached_calibration_is_the_in_process_one(tmp_path):
    import numpy as np

    from fwfs_rt.sim.loop import LoopSystem, closed_loop

    small = Telescope(diameter=4.0, subapertures=8, os=4)
    plain = LoopSystem(small)
    cached = LoopSystem(small, cache=tmp_path)
    for cal in ("instrument", "model"):
        a, b = plain.linear("mvm", 3e-2, calibration=cal), cached.linear("mvm", 3e-2, calibration=cal)
        # the same frames through the same arithmetic: equal bits, not just close
        np.testing.assert_array_equal(b.interaction, a.interaction)
        np.testing.assert_array_equal(b.reference, a.reference)
        np.testing.assert_array_equal(b.R, a.R)
        # the interaction matrix in chunks of actuators (a sweep's work units), assembled
        n = plain.dm.actuators
        chunks = [plain.push_pull(np.arange(k, min(k + 7, n)), cal) for k in range(0, n, 7)]
        np.testing.assert_array_equal(np.concatenate(chunks, axis=1), a.interaction)
    files = cached.calibration_files("instrument", 3e-2)
    assert all(f.exists() for f in files.values())
    # another process's system loads them (the files alone: a stored R is what it uses)
    loaded = LoopSystem(small, cache=tmp_path)
    np.save(files["R"], 2 * np.load(files["R"]))
    assert np.array_equal(loaded.linear("mvm", 3e-2).R, 2 * plain.linear("mvm", 3e-2).R)
    np.save(files["R"], plain.linear("mvm", 3e-2).R)
    again = LoopSystem(small, cache=tmp_path)
    # another regularisation: solved from the cached D, stored, equal to the retuned one
    np.testing.assert_array_equal(again.linear("mvm", 1e-2).R, plain.linear("mvm", 1e-2).R)
    assert again.calibration_files("instrument", 1e-2)["R"].exists()
    kw = dict(steps=30, settle=10, seed=3, sensing=0.7e-6, regularisation=3e-2)
    atm = plain.atmosphere(0.15, seed=3)
    assert closed_loop(again, "mvm+nope", atmosphere=atm.copy(), **kw).strehl == \
        closed_loop(plain, "mvm+nope", atmosphere=atm.copy(), **kw).strehl
    # the key follows the configuration
    assert LoopSystem(small, mvm_signal="slopes", cache=tmp_path).calibration_key("instrument") != \
        cached.calibration_key("instrument")
    assert cached.calibration_key("model") != cached.calibration_key("instrument")
    with pytest.raises(ValueError, match="cache"):
        plain.calibration_files("instrument")
    with pytest.raises(ValueError, match="calibration"):
        plain.push_pull([0], "lab")


def test_e2e_calibrates_once_and_equals_the_per_worker_table(tmp_path):
    # the calibration stage (push-pull chunks, inverses) runs once, the loops load it, and
    # the table is the one of workers that calibrated themselves, bit for bit; a second
    # run finds the cache and calibrates nothing
    kw = dict(bands=("R",), r0s=(0.139,), reconstructors=("mvm", "mvm+nope"), model_calibrated=(),
              retune_per_r0=(), tuning_r0=0.139, expansions=0, workers=1, nope_gains=(0.2, 0.3),
              screens="fft")
    first = e2e.run_e2e(e2e.quick_config(calibration_cache=str(tmp_path), **kw))
    assert "push-pull instrument" in first.seconds and "inverses" in first.seconds
    second = e2e.run_e2e(e2e.quick_config(calibration_cache=str(tmp_path), **kw))
    assert "push-pull instrument" not in second.seconds and "inverses" not in second.seconds
    per_worker = e2e.run_e2e(e2e.quick_config(**kw))
    strehls = [[r["strehl"] for r in res.runs] for res in (first, second, per_worker)]
    assert strehls[0] == strehls[1] == strehls[2]
    assert first.tuned == per_worker.tuned
    assert {r["gain"] for r in first.tuning_runs if r["reconstructor"] == "mvm+nope"} == {0.2, 0.3}
    with pytest.raises(ValueError, match="screens"):
        e2e.quick_config(screens="periodic")
    with pytest.raises(ValueError, match="nope_gains"):
        e2e.quick_config(nope_gains=())
