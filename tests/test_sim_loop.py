"""A short, small closed loop: it converges, and its long-exposure Strehl agrees with the
Marechal estimate where both are valid."""

import numpy as np
import pytest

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


def test_loop_command_writes_json_and_plot(tmp_path, capsys):
    import json

    import fwfs_rt.cli

    config = tmp_path / "loop.json"
    config.write_text(json.dumps({"subapertures": 8, "diameter": 4.0, "steps": 30, "settle": 10}))
    assert fwfs_rt.cli.main(["loop", "--config", str(config), "--reconstructor", "pcured",
                             "--output", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "long-exposure Strehl" in out
    data = json.loads((tmp_path / "out" / "loop.json").read_text())
    assert data["parameters"]["reconstructor"] == "pcured" and data["parameters"]["subapertures"] == 8
    assert 0 < data["strehl"] <= 1 and len(data["residual_rms_rad"]) == 30
    assert (tmp_path / "out" / "loop.png").stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"colour": "blue"}))
    with pytest.raises(SystemExit) as exc:
        fwfs_rt.cli.main(["loop", "--config", str(bad), "--output", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        fwfs_rt.cli.main(["loop", "--steps", "1", "--output", str(tmp_path)])
