"""The closed loop through faults (fwfs_rt.sim.faults): every fault kind acts where it
should (frames dropped, repeated, NaN, saturated, dead pixels, a cloud, a pupil shift, a
stuck actuator), no loop ever writes a non-finite command, refused frames are counted,
the supervisor flags stuck pixels and recalibrates a misregistered sensor through the
pipeline's lock-free reconfiguration, and the fault table and its command."""

from dataclasses import replace

import numpy as np
import pytest

import fwfs_rt.cli
from fwfs_rt.sim.faults import DEFAULT_FAULTS, Fault, fault_table
from fwfs_rt.sim.loop import LoopConfig, LoopSystem, Telescope, closed_loop

SMALL = Telescope(diameter=4.0, subapertures=8, os=4)


@pytest.fixture(scope="module")
def system():
    return LoopSystem(SMALL)


@pytest.fixture(scope="module")
def config(system):
    bright = float(system.model.intensity(np.zeros((SMALL.N, SMALL.N))).max())
    # the seed calibrated on the detector model, as when these expectations were measured
    # (with the instrument calibration, now the loop's default, the supervisor also
    # recalibrates at step 123 after the dead pixels)
    return LoopConfig(steps=220, settle=60, seed=1, saturation=10 * bright, max_saturated=0.02,
                      lock_factor=10.0, calibration="model"), bright


def test_each_fault_acts_and_no_command_is_ever_non_finite(system, config):
    cfg, bright = config
    ref = closed_loop(system, "mvm", config=cfg)
    cases = {
        "drop": (Fault("drop", 100, 5), dict(frames=215, refused=0)),
        "repeat": (Fault("repeat", 100, 5), dict(frames=220, refused=0)),
        "nan": (Fault("nan", 100, 10, region=(0, 16, 0, 16)), dict(frames=220, refused=10)),
        "saturate": (Fault("saturate", 100, 20, region=(3, 7, 3, 7), value=20 * bright),
                     dict(frames=220, refused=20)),
    }
    for name, (fault, want) in cases.items():
        res = closed_loop(system, "mvm", config=replace(cfg, faults=(fault,)))
        refused = sum(v for s, v in res.statuses.items() if s in fwfs_rt.pipeline.REFUSED)
        assert sum(res.statuses.values()) == want["frames"] and refused == want["refused"], (name, res.statuses)
        assert res.non_finite_commands == 0
        # before the fault the loop is the fault-free one, bit for bit (paired seeds)
        np.testing.assert_array_equal(res.residual_rms[:100], ref.residual_rms[:100])
    # faults that change the optics or the mirror degrade the loop, permanently
    for fault in (Fault("dead", 100, 0, count=20), Fault("pupil_shift", 100, 0), Fault("stuck_actuator", 100, 0)):
        res = closed_loop(system, "mvm", config=replace(cfg, faults=(fault,)))
        assert res.non_finite_commands == 0 and res.strehl < ref.strehl, (fault.kind, res.strehl, ref.strehl)
    cloud = closed_loop(system, "mvm", config=replace(cfg, faults=(Fault("cloud", 100, 50, value=0.1),)))
    assert not np.array_equal(cloud.residual_rms[100:150], ref.residual_rms[100:150])


def test_supervisor_flags_dead_pixels_and_recalibrates(system, config):
    cfg, _ = config
    dead = replace(cfg, faults=(Fault("dead", 100, 0, count=20),))
    alone = closed_loop(system, "mvm", config=dead)
    helped = closed_loop(system, "mvm", config=replace(dead, supervise=True))
    # a reading unchanged at 5 frames after the first (steps 101-105) flags the pixel: the
    # map goes to the pipeline at step 105
    assert helped.actions == [(105, "bad-pixel map +20 pixels")], helped.actions
    assert helped.strehl > alone.strehl + 0.02, (helped.strehl, alone.strehl)
    shifted = replace(cfg, faults=(Fault("pupil_shift", 100, 0),))
    alone = closed_loop(system, "mvm", config=shifted)
    helped = closed_loop(system, "mvm", config=replace(shifted, supervise=True))
    assert any(w.startswith("seed recalibrated on the instrument") and "mirror re-registered" in w
               for _, w in helped.actions), helped.actions
    assert helped.strehl > alone.strehl + 0.1, (helped.strehl, alone.strehl)
    with pytest.raises(ValueError, match="supervise"):     # it reconfigures a pipeline only
        closed_loop(system, system.reconstructor("mvm", engine="python"),
                    config=replace(cfg, supervise=True, steps=5, settle=1))


def test_fault_table_and_command(system, config, tmp_path, capsys):
    cfg, bright = config
    faults = (Fault("nan", 100, 10, region=(0, 16, 0, 16)), Fault("drop", 100, 5))
    table = fault_table(system, reconstructors=("mvm",), faults=faults, config=cfg)
    rows = {r["fault"]: r for r in table["rows"]}
    assert rows["nan"]["refused"] == 10 and rows["drop"]["refused"] == 0
    assert all(r["non_finite_commands"] == 0 and r["recover"] is not None for r in rows.values())
    assert abs(rows["nan"]["strehl_lost"]) < 0.02
    assert fwfs_rt.cli.main(["faults", "--quick", "--steps", "200", "--output", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "| NaN burst, 10 frames | mvm |" in text and "non-finite commands in any loop: 0" in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["faults.csv", "faults.json", "faults.md", "faults.png"]


def test_fault_specifications_are_checked(system):
    with pytest.raises(ValueError, match="kind"):
        Fault("meteor", 10)
    with pytest.raises(ValueError, match="cloud"):
        Fault("cloud", 10, 5, value=2.0)
    with pytest.raises(ValueError, match="region"):
        closed_loop(system, "mvm", steps=5, settle=1, faults=(Fault("nan", 1, 1, region=(0, 99, 0, 4)),))
    with pytest.raises(ValueError, match="faults"):
        LoopConfig(faults=("drop",))
    assert {f.kind for f in DEFAULT_FAULTS} == set(fwfs_rt.sim.faults.FAULT_KINDS)
