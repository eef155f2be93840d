"""The paper's sensor comparison, the unseen-mode study and the non-linear regime, on a
small grid (N = 64, D = 16), and their command-line entry points."""

import csv

import numpy as np
import pytest

import fwfs_rt.cli
from fwfs_rt.studies import nonlinear as nl
from fwfs_rt.studies import sensor_comparison as sc
from fwfs_rt.studies import unseen_modes as um

from conftest import D, N


@pytest.fixture(scope="module")
def comparison():
    names = ["pyramid", "cone", "three_sided_pyramid", "flattened_pyramid", "x_roof", "iquad"]
    return sc.compare_sensors(N=N, D=D, rms=0.2, seed=1, iterations=60, names=names,
                              progress=False)


def test_pyramid_cone_and_three_sided_converge_fast(comparison):
    e = lambda name, k: comparison.at("noise-free", name, k)  # noqa: E731
    for name in ("pyramid", "cone", "three_sided_pyramid"):
        assert e(name, 30) < 1e-3, name
        assert comparison.final("noise-free", name) < 1e-4, name
    # the cone is among the fastest (the paper: pyramid and cone fastest); the paper found
    # the 3-sided slightly slower after tuning for the pyramid; with the untuned
    # steepest-descent step it is as fast here (within a factor 2 of the faster one)
    assert e("cone", 10) <= e("pyramid", 10)
    assert e("three_sided_pyramid", 10) <= 2 * min(e("pyramid", 10), e("cone", 10))


def test_flattened_pyramid_and_iquad_are_slow(comparison):
    e = lambda name, k: comparison.at("noise-free", name, k)  # noqa: E731
    assert e("flattened_pyramid", 10) > 5 * e("pyramid", 10)
    assert e("flattened_pyramid", 30) > 20 * e("pyramid", 30)
    assert e("iquad", 30) > 20 * e("pyramid", 30)


def test_roof_stagnates_on_what_it_cannot_see(comparison):
    e = comparison.errors["noise-free"]["x_roof"]
    assert e[-1] > 0.05                      # far from the truth ...
    assert (e[29] - e[-1]) < 1e-3 * e[29]    # ... and no longer moving
    res = comparison.residuals["noise-free"]["x_roof"]
    on = comparison.pupil > 0
    # the residual is a phase varying along y only (each row constant across the pupil):
    # the x-roof's null space; its low-order part is the tilt along y
    rows = np.array([res[i][on[i]].mean() if on[i].any() else 0.0 for i in range(N)])
    profile = np.where(on, rows[:, None], 0.0)
    assert np.sum((res - profile)[on] ** 2) < 1e-6 * np.sum(res[on] ** 2)


def test_photon_noise_limits_the_error(comparison):
    for name in ("pyramid", "cone"):
        noisy = comparison.final("photon noise", name)
        assert comparison.final("noise-free", name) < noisy < 0.3


def test_a_sensors_noise_is_its_own(comparison):
    """Each sensor draws its photon noise from a seed of its own (the seed and its name):
    alone, or after other sensors, it gets the same noise, so the same errors exactly
    (the same process, the same FFTW plans)."""
    alone = sc.compare_sensors(N=N, D=D, rms=0.2, seed=1, iterations=60, names=["iquad", "cone"],
                               progress=False)
    for name in ("iquad", "cone"):
        for noise in ("noise-free", "photon noise"):
            assert np.array_equal(alone.errors[noise][name], comparison.errors[noise][name])
    # and the sensors' noises are not one draw: two sensors' seeds give different streams
    a, b = (np.random.default_rng(sc.noise_seed(1, n)).random(4) for n in ("cone", "iquad"))
    assert not np.array_equal(a, b)


def test_comparison_outputs(comparison, tmp_path):
    paths = sc.write_outputs(comparison, tmp_path)
    assert all(p.is_file() and p.stat().st_size > 1000 for p in paths)
    with open(tmp_path / "sensor_comparison.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 * 2 * 60
    assert "| pyramid |" in sc.table(comparison)


def test_unseen_modes_find_the_roofs_tilt_and_nothing_for_the_pyramid(tmp_path):
    res = um.unseen_modes(N=N, D=D, names=["x_roof", "pyramid", "iquad"], count=3, progress=False)
    # the x-roof is blind to every phase constant along x: D - 1 modes without piston
    assert res.null_dimension["x_roof"] == D - 1
    name, fraction = res.null_zernike["x_roof"]
    assert name == "tilt y" and fraction > 0.999
    assert res.null_dimension["pyramid"] == 0 and res.null_dimension["iquad"] == 0
    # the iQuad sees its weakest mode far worse than the pyramid sees its own
    assert res.weakest_seen["iquad"][0] < 0.3 * res.weakest_seen["pyramid"][0]
    paths = um.write_outputs(res, tmp_path)
    assert all(p.is_file() for p in paths)


def test_nope_beats_linear_by_ten_at_one_radian():
    res = nl.nonlinear_regime(N=N, D=D, rms_values=(0.1, 1.0), iterations=100, progress=False)
    lin, flat, seeded = (res.errors[m][1] for m in nl.METHODS)
    assert flat * 10 <= lin, (flat, lin)
    assert seeded * 10 <= lin
    assert res.errors["linear"][0] < 0.02    # the linear regime: least squares is good


def test_cli_studies_run_and_validate(tmp_path, capsys):
    assert fwfs_rt.cli.main(["compare-sensors", "--N", "64", "--D", "16", "--iterations", "5",
                             "--workers", "1", "--output", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and (tmp_path / "sensor_comparison.png").is_file()
    assert fwfs_rt.cli.main(["nonlinear", "--N", "64", "--D", "16", "--rms", "0.5",
                             "--iterations", "5", "--workers", "1", "--output", str(tmp_path)]) == 0
    assert (tmp_path / "nonlinear.csv").is_file()
    for argv in (["compare-sensors", "--N", "64", "--D", "20"],        # Zernike needs N >= 4D
                 ["nonlinear", "--rms", "-1"], ["unseen-modes", "--modes", "0"],
                 ["unseen-modes", "--workers", "0"], ["nonlinear", "--scheduler", "tcp://a b"],
                 ["compare-sensors", "--scheduler", " "]):
        with pytest.raises(SystemExit) as exc:
            fwfs_rt.cli.main(argv + ["--output", str(tmp_path)])
        assert exc.value.code == 2
