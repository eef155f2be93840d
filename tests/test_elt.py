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


def test_e2e_elt_refuses_quick(capsys):
    with pytest.raises(SystemExit) as e:
        fwfs_rt.cli.main(["e2e", "--elt", "--quick"])
    assert e.value.code == 2
    assert "--elt" in capsys.readouterr().err
