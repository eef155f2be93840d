"""The core runs with numpy and scipy alone: with the extras (taichi, matplotlib, aotools,
tqdm) blocked from import in a fresh interpreter, a sensor is built, NOPE runs, the
mirror, the MVM and PCuReD (given its training phases) calibrate and reconstruct; what
needs an extra says which one to install."""

import subprocess
import sys
import textwrap

BLOCK = textwrap.dedent("""
    import sys
    for name in ("taichi", "matplotlib", "aotools", "tqdm", "taichi_kernels"):
        sys.modules[name] = None          # import of a None entry raises ImportError
""")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-W", "error", "-c", BLOCK + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=300)


def test_core_without_extras():
    res = _run("""
        import numpy as np
        import fwfs_rt
        N, D = 48, 12
        pupil = fwfs_rt.disc_pupil(N, D)
        sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, 12), dtype="float64")
        y, x = np.mgrid[:N, :N] / N
        truth = 0.2 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * y) * pupil
        frame = sensor.intensity(truth)
        res = fwfs_rt.Nope(sensor, iterations=30).reconstruct(frame)
        on = pupil > 0
        err = np.std((res.phase - truth)[on]) / np.std(truth[on])
        assert res.status == "completed" and err < 0.05, err
        dm = fwfs_rt.FriedDM(D, pupil)
        mvm = fwfs_rt.MVM(sensor, dm)
        phases = np.stack([np.roll(truth, k, axis=1) for k in range(8)])
        pcured = fwfs_rt.PCuReD(sensor, dm, training=phases)
        seeded = fwfs_rt.NopeReconstructor(mvm, iterations=3)
        for rec in (mvm, pcured, seeded):
            c = rec.reconstruct(frame)
            assert c.shape == (dm.actuators,) and np.all(np.isfinite(c))
        for name in ("taichi", "matplotlib", "aotools", "tqdm"):
            assert sys.modules[name] is None, name     # nothing replaced the block
        print("core ok")
    """)
    assert res.returncode == 0 and "core ok" in res.stdout, res.stderr


def test_missing_extras_are_named():
    res = _run("""
        import numpy as np
        import fwfs_rt
        pupil = fwfs_rt.disc_pupil(48, 12)
        ms = fwfs_rt.masks.pyramid(48, 12)
        cases = {
            "plots": lambda: __import__("fwfs_rt.plots"),
            "taichi": lambda: fwfs_rt.Sensor(pupil, ms, backend="taichi"),
            "sim": lambda: fwfs_rt.PCuReD(fwfs_rt.Sensor(pupil, ms), fwfs_rt.FriedDM(12, pupil)),
        }
        for extra, call in cases.items():
            try:
                call()
            except ImportError as e:
                assert f"fwfs_rt[{extra}]" in str(e), (extra, str(e))
            else:
                raise AssertionError(f"{extra}: no ImportError")
        from fwfs_rt.sim.atmosphere import FrozenFlowAtmosphere
        try:
            FrozenFlowAtmosphere(16, 0.5, 0.15)
        except ImportError as e:
            assert "fwfs_rt[sim]" in str(e)
        print("named ok")
    """)
    assert res.returncode == 0 and "named ok" in res.stdout, res.stderr


def test_command_line_names_the_missing_extra(tmp_path):
    res = _run(f"""
        import fwfs_rt.cli
        raise SystemExit(fwfs_rt.cli.main(["demo", "--output", {str(tmp_path)!r}]))
    """)
    assert res.returncode == 1, (res.returncode, res.stderr)
    # the demo needs both the plots and the sim extras: the first one it imports is named
    assert "fwfs-rt demo: error:" in res.stderr, res.stderr
    assert "fwfs_rt[plots]" in res.stderr or "fwfs_rt[sim]" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
