"""The latency harness (fwfs_rt.latency, ``fwfs-rt bench latency``): a short run of the
small case as a gate on ratios (never absolute times), the baseline comparison and its
exit status, the outputs, bad arguments."""

import json

import numpy as np
import pytest

from fwfs_rt import cli, latency

# The gate's band for frame / floor (p50) of the small case with k = 1 (N = 64, D = 28:
# PCuReD, 1 NOPE iteration, fit, integrator against 6 best-plan 64 x 64 transforms).
# Measured on the 2-core development machine shared by several jobs (load average
# 8-13), 6 runs of 300 frames plus 3 runs of this test: 3.7-4.9 (at N = 64 the
# transforms are ~4 us each, so the pipeline's other stages weigh more than at ELT
# scale). The pipeline does the 6 transforms and more, so below 1 means the floor or
# the timing is broken; the upper bound is 2.5x the worst measured, wide enough for a
# noisier machine, and still fails a gross regression (plans fallen back to estimated
# ones, a stage gone quadratic). Regressions of 10 % are --baseline's job, on a quiet
# machine. The jitter ratio varied 0.5-33 across those runs: it is reported, not gated.
GATE_RATIO = (1.0, 12.0)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("latency")
    status = cli.main(["bench", "latency", "--iterations", "1", "--frames", "300", "--output", str(out)])
    assert status == 0
    return out, json.loads((out / "latency.json").read_text())


def test_gate_ratio_and_outputs(short_run):
    out, result = short_run
    assert (out / "latency.png").stat().st_size > 0
    (row,) = result["rows"]
    assert row["iterations"] == 1 and row["threads"] == 1 and len(row["frame_us_all"]) == 300
    f = row["frame_us"]
    assert f["p50"] <= f["p90"] <= f["p99"] <= f["p99.9"] <= f["max"]
    # the stages are parts of the frame: their medians cannot exceed the frame's p99
    assert sum(v for k, v in row["stages_median_us"].items() if k != "total") <= f["p99"]
    assert GATE_RATIO[0] <= row["ratio_p50"] <= GATE_RATIO[1], row["ratio_p50"]
    assert np.isfinite(row["jitter_ratio"]) and row["jitter_ratio"] > 0


def _with_ratio(result, factor):
    b = json.loads(json.dumps({k: v for k, v in result.items()}))
    for r in b["rows"]:
        r["ratio_p50"] *= factor
    return b


def test_baseline_flags_a_regression_over_ten_percent(short_run):
    _, result = short_run
    ok, lines = latency.compare_to_baseline(result, _with_ratio(result, 1 / 1.2))   # now 20 % above
    assert not ok and "REGRESSION" in lines[0]
    ok, lines = latency.compare_to_baseline(result, _with_ratio(result, 1 / 1.05))  # 5 % above: within
    assert ok and "REGRESSION" not in lines[0]
    ok, _ = latency.compare_to_baseline(result, _with_ratio(result, 2.0))          # faster
    assert ok
    other = dict(result, rows=[dict(result["rows"][0], iterations=7)])
    ok, lines = latency.compare_to_baseline(other, result)
    assert ok and "not in the baseline" in lines[0]
    with pytest.raises(ValueError, match="--baseline"):
        latency.compare_to_baseline(result, dict(result, case="elt"))
    with pytest.raises(ValueError, match="--baseline"):
        latency.compare_to_baseline(result, {"rows": None})


def test_cli_exits_non_zero_on_a_regression(short_run, tmp_path):
    _, result = short_run
    base = tmp_path / "baseline.json"
    base.write_text(json.dumps(_with_ratio(result, 0.3)))   # a baseline 3x faster than any run here
    assert cli.main(["bench", "latency", "--iterations", "1", "--frames", "50", "--output", str(tmp_path),
                     "--baseline", str(base)]) == 1
    base.write_text(json.dumps(_with_ratio(result, 5.0)))
    assert cli.main(["bench", "latency", "--iterations", "1", "--frames", "50", "--output", str(tmp_path),
                     "--baseline", str(base)]) == 0


@pytest.mark.parametrize("argv, message", [
    (["--frames", "0"], "--frames"),
    (["--iterations", "-1"], "--iterations"),
    (["--threads", "0"], "--threads"),
    (["--pin", "-3"], "--pin"),
])
def test_bad_arguments(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "latency", "--output", str(tmp_path), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_baseline_file(tmp_path, capsys):
    bad = tmp_path / "b.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "latency", "--frames", "5", "--output", str(tmp_path), "--baseline", str(bad)])
    assert e.value.code == 2 and "--baseline" in capsys.readouterr().err


def test_jitter_ratio_is_the_ratio_of_the_spreads():
    # subject p99 / p50 = 3 (a 100-call ramp 1..100 scaled: p50 50.5, p99 99.01), floor 1.5
    ramp = np.arange(1, 101, dtype=float)
    subject, floor = ramp, 50 + ramp / 2
    expect = (np.percentile(subject, 99) / np.percentile(subject, 50)) / (np.percentile(floor, 99) / np.percentile(floor, 50))
    assert latency.jitter_ratio(subject, floor) == pytest.approx(expect, rel=1e-12)
    assert latency.jitter_ratio(floor, floor) == 1.0
    with pytest.raises(ValueError, match="non-empty"):
        latency.jitter_ratio([], floor)


def test_best_floor_plans_and_checks_its_arguments():
    plan = latency.best_floor(16, "float32", plannings=2, calls=20)
    assert plan.time_calls(3, 1, 1).shape == (3,)
    assert latency.best_floor(16, "float64", plannings=1).description
    for kwargs, name in (({"plannings": 0}, "plannings"), ({"dtype": "float16"}, "dtype"),
                         ({"planner": "exhaustive"}, "planner")):
        with pytest.raises(ValueError, match=name):
            latency.best_floor(16, **kwargs)
