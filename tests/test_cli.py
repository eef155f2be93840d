"""The command line (``python -m fwfs_rt demo``) and the sensor gallery figure."""

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase


def _run(*args, cwd):
    """``python -m fwfs_rt ARGS`` in a fresh interpreter that imports the same fwfs_rt
    as this test (installed, or the source tree in development)."""
    env = dict(os.environ)
    package_root = str(pathlib.Path(fwfs_rt.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    env.setdefault("MPLBACKEND", "Agg")
    return subprocess.run([sys.executable, "-m", "fwfs_rt", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_demo_writes_a_figure(tmp_path):
    import matplotlib.image

    r = _run("demo", "--output", str(tmp_path), "--N", "64", "--D", "16", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wrote "), r.stdout
    path = pathlib.Path(lines[0][len("wrote "):])
    if not path.is_absolute():
        path = tmp_path / path
    assert path.is_file()
    assert path.resolve() == (tmp_path / "demo_sensors.png").resolve()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    h, w = img.shape[:2]
    assert 400 <= h <= 4000 and 600 <= w <= 6000, img.shape
    rgb = img[..., :3]
    assert float(rgb.std()) > 0.05  # not blank
    # the detector panels are dark (inferno) and the masks colourful: many distinct colours
    assert len(np.unique((rgb[::4, ::4] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200


def test_demo_creates_nested_output_folder(tmp_path):
    out = tmp_path / "a" / "b"
    r = _run("demo", "--output", str(out), "--N", "32", "--D", "8", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (out / "demo_sensors.png").is_file()


@pytest.mark.parametrize("args, name", [
    (["--D", "100", "--N", "64"], "--D"),
    (["--D", "0"], "--D"),
    (["--N", "1"], "--N"),
    (["--N", "sixty"], "--N"),
    (["--rms", "-1"], "--rms"),
    (["--rms", "nan"], "--rms"),
    (["--seed", "-3"], "--seed"),
])
def test_demo_bad_arguments_exit_2(tmp_path, args, name):
    r = _run("demo", "--output", str(tmp_path / "out"), *args, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert "error" in r.stderr and name in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_demo_output_that_is_a_file_exits_2(tmp_path):
    f = tmp_path / "taken"
    f.write_text("")
    r = _run("demo", "--output", str(f), "--N", "32", "--D", "8", cwd=tmp_path)
    assert r.returncode == 2 and "--output" in r.stderr and "Traceback" not in r.stderr


def test_no_subcommand_exits_2(tmp_path):
    r = _run(cwd=tmp_path)
    assert r.returncode == 2 and "usage: fwfs-rt" in r.stderr


def test_main_in_process(tmp_path, capsys):
    from fwfs_rt import cli

    assert cli.main(["demo", "--output", str(tmp_path), "--N", "32", "--D", "8"]) == 0
    out = capsys.readouterr().out.strip()
    assert out == f"wrote {tmp_path / 'demo_sensors.png'}"
    with pytest.raises(SystemExit) as e:
        cli.main(["demo", "--N", "64", "--D", "100"])
    assert e.value.code == 2
    assert "--D" in capsys.readouterr().err


# ---- sensor_gallery ---------------------------------------------------------------------

def test_gallery_bad_arguments(tmp_path):
    from fwfs_rt.plots import sensor_gallery

    N, D = 32, 8
    pupil = fwfs_rt.disc_pupil(N, D)
    phase = np.zeros((N, N))
    cat = fwfs_rt.masks.catalogue(N, D)
    with pytest.raises(ValueError, match="mask_sets"):
        sensor_gallery(pupil, phase, {}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="mask_sets"):
        sensor_gallery(pupil, phase, {"p": np.ones((N, N))}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="phi"):
        sensor_gallery(pupil, np.zeros((N, N + 1)), cat, tmp_path / "x.png")
    with pytest.raises(ValueError, match="dtype"):
        sensor_gallery(pupil, phase, cat, tmp_path / "x.png", dtype="int8")
    assert not (tmp_path / "x.png").exists()


def test_gallery_one_sensor_float32(tmp_path):
    from fwfs_rt.plots import sensor_gallery

    N, D = 32, 8
    pupil = fwfs_rt.disc_pupil(N, D)
    phase = von_karman_phase(N, D, rms=0.5, seed=2)
    cat = fwfs_rt.masks.catalogue(N, D)
    p = sensor_gallery(pupil, phase, {"bio_edge_grey": cat["bio_edge_grey"]},
                       str(tmp_path / "one.png"), dtype="float32", show_input=False)
    assert isinstance(p, pathlib.Path) and p.is_file()
