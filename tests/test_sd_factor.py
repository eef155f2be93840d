"""The SD-factor study (fwfs_rt.studies.sd_factor, docs/spec.md section 2.1): known answers
of the sensitivity (the photon bound s <= 2, the x-roof's exact null space), the
modulation trade-off, the linear range's definition met to the bisection's resolution,
the outputs and the command line."""

import math

import numpy as np
import pytest

pytest.importorskip("aotools")

import fwfs_rt.cli  # noqa: E402
from fwfs_rt import masks  # noqa: E402
from fwfs_rt.pupil import disc_pupil  # noqa: E402
from fwfs_rt.sensor import Sensor  # noqa: E402
from fwfs_rt.studies import sd_factor as sd  # noqa: E402

N, D = 64, 16


@pytest.fixture(scope="module")
def res():
    return sd.sd_factor(N, D, modulations=(1.0, 2.0, 3.0))


def test_sensitivity_known_answers(res):
    # Fisher information per photon of a phase amplitude is at most 4 per rad^2 (s <= 2),
    # for every sensor and mode; float64 rounding of the sums is ~1e-13 relative
    for r in res.rows:
        for mode, v in r["modes"].items():
            assert 0.0 <= v["sensitivity"] <= 2.0 + 1e-9, (r["label"], mode, v)
    # the x-roof sees no phase that varies along y only: its derivative is zero up to
    # rounding (frames of order 1, sums of ~1e3 terms of 1e-16)
    for f in sd.frequencies(D):
        assert res.value("x_roof", f"cos {f}/pupil along y", "sensitivity") < 1e-8
        assert math.isnan(res.value("x_roof", f"cos {f}/pupil along y", "linear_range"))
        assert res.value("x_roof", f"cos {f}/pupil along x", "sensitivity") > 1.0
    assert res.value("x_roof", "tilt y", "sensitivity") < 1e-8
    assert res.value("x_roof", "weakest mode (Jacobian SVD)", "sensitivity") < 1e-8
    # the iQuad's weakest-seen mode is seen, but worse than any of its other modes
    weak = res.value("iquad", "weakest mode (Jacobian SVD)", "sensitivity")
    iquad = next(r for r in res.rows if r["label"] == "iquad")
    assert 0 < weak < min(v["sensitivity"] for k, v in iquad["modes"].items() if not k.startswith("weakest"))
    assert iquad["unseen"]["null_dimension"] == 0
    roof = next(r for r in res.rows if r["label"] == "x_roof")
    assert roof["unseen"]["null_dimension"] == D - 1     # the functions of y alone, piston aside


def test_modulation_trades_sensitivity_for_linear_range(res):
    # the pyramid's tilt: sensitivity falls and linear range grows with the modulation
    # radius (measured at N=64, D=16: s 1.45 -> 0.14, L 0.52 -> 3.7 rad from 0 to 3 lambda/D)
    series = ["pyramid"] + [f"pyramid, modulation {m:g} lambda/D" for m in (1.0, 2.0, 3.0)]
    s = [res.value(n, "tilt x", "sensitivity") for n in series]
    L = [res.value(n, "tilt x", "linear_range") for n in series]
    assert all(a > b for a, b in zip(s, s[1:])), s
    assert all(a < b for a, b in zip(L, L[1:])), L
    # the catalogue's modulated pyramid (3 lambda/D) is the series' own 3 lambda/D entry
    assert res.value("modulated_pyramid", "tilt x", "sensitivity") == pytest.approx(s[-1], rel=1e-12)


def test_linear_range_meets_its_definition():
    # r(a)/a leaves the 10 % band at L: inside just below, outside just above. 10 log-scale
    # bisections of a scan step of 1000^(1/35) leave a bracket of ratio 1.22^(1/1024) =
    # 1.0002, so 0.1 % on either side is outside the bracket
    pupil = disc_pupil(N, D)
    sensor = Sensor(pupil, masks.pyramid(N, N // 4), dtype="float64")
    h = sd.study_modes(pupil, D)["tilt x"]
    L = sd.linear_range(sensor, h)
    zero = np.zeros((N, N))
    I0, d = sensor.intensity(zero), sensor.derivative(zero, h)

    def gain(a):
        return float(np.sum(d * (sensor.intensity(a * h) - I0))) / float(np.sum(d * d)) / a

    assert abs(gain(L / 1.001) - 1) <= 0.1 < abs(gain(L * 1.001) - 1)
    assert all(abs(gain(a) - 1) <= 0.1 for a in np.geomspace(0.01, L / 1.001, 12))
    assert sd.linear_range(sensor, h, tolerance=0.2) > L


def test_outputs_and_command(tmp_path, capsys, res):
    paths = sd.write_outputs(res, tmp_path, command="fwfs-rt sd-factor ...")
    assert sorted(p.name for p in paths) == ["sd_factor.csv", "sd_factor.md", "sd_factor.png"]
    text = (tmp_path / "sd_factor.md").read_text()
    assert "fwfs-rt sd-factor ..." in text and "null space of dimension" in text
    assert len((tmp_path / "sd_factor.csv").read_text().splitlines()) == 1 + sum(len(r["modes"]) for r in res.rows)
    out = tmp_path / "cli"
    assert fwfs_rt.cli.main(["sd-factor", "--N", "48", "--D", "12", "--modulations", "2",
                             "--workers", "1", "--output", str(out)]) == 0
    assert "Made by `fwfs-rt sd-factor --N 48 --D 12 --modulations 2" in (out / "sd_factor.md").read_text()
    for bad in (["--modulations", "0"], ["--modulations", "-1"], ["--workers", "0"], ["--N", "40", "--D", "12"]):
        with pytest.raises(SystemExit) as e:
            fwfs_rt.cli.main(["sd-factor", *bad, "--output", str(tmp_path / "x")])
        assert e.value.code == 2
    with pytest.raises(ValueError, match="names"):
        sd.sd_factor(N, D, names=["nope"])
    with pytest.raises(ValueError, match="modulations"):
        sd.sd_factor(N, D, modulations=(float("nan"),))
