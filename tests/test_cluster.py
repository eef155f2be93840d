"""Sweeps on a Dask cluster (fwfs_rt.cluster): the same tasks give the same results, in
task order, in this process and on a local cluster of 2 worker processes; the e2e table
is the same bit for bit (exact equality: every loop is a function of its task alone, so
nothing is allowed to differ, not even rounding); the command line runs on an existing
cluster by its address."""

import csv
import json
import functools
import math
import pickle
import subprocess
import sys

import pytest

distributed = pytest.importorskip("distributed")

import fwfs_rt.cli  # noqa: E402
from fwfs_rt.cluster import Sweep  # noqa: E402
from fwfs_rt.sim.e2e import quick_config, run_e2e, write_outputs  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    from fwfs_rt.cluster import THREAD_VARIABLES

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", env=dict(THREAD_VARIABLES)) as c:
        yield c


# R band at 9.7 cm: the non-linear regime, where any difference in a loop would grow
CONFIG = quick_config(bands=("R",), r0s=(0.097,), seeds=(1,), workers=1)


def in_fresh_interpreter(code: str, directory):
    """What `code` (which assigns ``result``) gives in a fresh interpreter (pickled back).

    The in-process references run there, not in this process: FFTW reuses the wisdom of
    any plan measured earlier in a process for the same sizes, even for an estimated
    plan, and a different plan rounds differently (measured: 1 ulp after this suite's
    other tests). The simulator's and the studies' plans are estimated, so fresh
    processes -- this one's reference and the cluster's workers -- agree exactly."""
    path = directory / "result.pkl"
    script = code + f"\nimport pickle\nwith open({str(path)!r}, 'wb') as f:\n    pickle.dump(result, f)\n"
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    with open(path, "rb") as f:
        return pickle.load(f)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    return in_fresh_interpreter("from fwfs_rt.sim.e2e import quick_config, run_e2e\n"
                                "result = run_e2e(quick_config(bands=('R',), r0s=(0.097,), seeds=(1,), workers=1))",
                                tmp_path_factory.mktemp("e2e"))


def _content(runs):
    """A run without its timings (seconds per part differ from run to run)."""
    out = []
    for r in runs:
        r = {k: v for k, v in r.items() if k != "seconds"}
        if r.get("nope"):
            r["nope"] = {k: v for k, v in r["nope"].items() if k != "seconds_per_step"}
        out.append(r)
    return out


def test_e2e_on_a_local_cluster_equals_in_process(cluster, in_process):
    on_cluster = run_e2e(CONFIG, scheduler=cluster)
    # one table run per reconstructor of the table (one band, r0 and seed), tuning runs besides
    assert {r["reconstructor"] for r in in_process.runs} >= set(CONFIG.reconstructors)
    assert len(in_process.tuning_runs) > 10
    assert _content(on_cluster.runs) == _content(in_process.runs)        # exact, in order
    assert _content(on_cluster.tuning_runs) == _content(in_process.tuning_runs)
    assert on_cluster.tuned == in_process.tuned and on_cluster.gain_per_r0 == in_process.gain_per_r0
    assert on_cluster.table() == in_process.table()


def test_e2e_command_on_an_existing_cluster(cluster, in_process, tmp_path, capsys):
    # the command line, given the cluster's address, writes the in-process table
    out = tmp_path / "cluster"
    assert fwfs_rt.cli.main(["e2e", "--quick", "--seeds", "1", "--bands", "R", "--r0s", "0.097",
                             "--scheduler", cluster.scheduler_address, "--output", str(out)]) == 0
    write_outputs(in_process, tmp_path / "local")
    with open(out / "e2e.csv") as a, open(tmp_path / "local" / "e2e.csv") as b:
        assert list(csv.reader(a)) == list(csv.reader(b))
    assert (out / "e2e_table.md").read_text() == (tmp_path / "local" / "e2e_table.md").read_text()


def test_sweep_keeps_task_order_and_raises_task_errors(cluster):
    tasks = [9.0, 4.0, 1.0, 0.25, 16.0, 2.0]
    with Sweep(scheduler=cluster) as sweep:
        assert sweep.map(math.sqrt, tasks, progress=True) == [math.sqrt(t) for t in tasks]
        assert sweep.map(functools.partial(pow, 2), [3, 1, 2]) == [8, 2, 4]
        assert sweep.map(math.sqrt, []) == []
        with pytest.raises(ValueError, match="math domain error"):
            sweep.map(math.sqrt, [1.0, -1.0, 4.0])
    assert cluster.status.name == "running"              # a cluster passed in is left open
    with Sweep(workers=1) as sweep:                     # this process: the same contract
        assert sweep.client is None and sweep.map(math.sqrt, tasks) == [math.sqrt(t) for t in tasks]
        with pytest.raises(ValueError, match="math domain error"):
            sweep.map(math.sqrt, [-1.0])


def test_sweep_bad_input():
    for workers in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            Sweep(workers=workers)
    for scheduler in ("", 8786, object()):
        with pytest.raises(ValueError, match="scheduler"):
            Sweep(scheduler=scheduler)
    with pytest.raises(ValueError, match="scheduler: cannot connect"):
        Sweep(scheduler="tcp://127.0.0.1:9", timeout=2)      # nothing listens on port 9
    with pytest.raises(SystemExit) as e:
        fwfs_rt.cli.main(["e2e", "--scheduler", "tcp://a b"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        fwfs_rt.cli.main(["e2e", "--workers", "0"])
    assert e.value.code == 2


def test_sd_factor_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    from fwfs_rt.studies import sd_factor as sd

    kw = dict(N=48, D=12, names=["pyramid", "iquad"], modulations=(2.0,))
    here = in_fresh_interpreter(f"from fwfs_rt.studies import sd_factor as sd\nresult = sd.sd_factor(workers=1, **{kw!r}).rows",
                                tmp_path)
    there = sd.sd_factor(scheduler=cluster, **kw).rows
    # bit for bit (JSON writes every float exactly, nan as NaN)
    assert json.dumps(there) == json.dumps(here)


def test_fault_table_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    from fwfs_rt.sim.faults import fault_table

    # the same set-up here (for the cluster's run) and in the fresh interpreter
    setup = ("from fwfs_rt.sim.faults import Fault, fault_table\n"
             "from fwfs_rt.sim.loop import LoopConfig, LoopSystem, Telescope\n"
             "system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))\n"
             "cfg = LoopConfig(r0=0.157, steps=150, settle=50, seed=1, supervise=True)\n"
             "faults = (Fault('nan', 60, 10, region=(0, 16, 0, 16)), Fault('dead', 60, 0, count=5))\n"
             "kw = dict(reconstructors=('mvm', 'mvm+nope'), faults=faults, config=cfg)\n")
    here = in_fresh_interpreter(setup + "result = fault_table(system, **kw)", tmp_path)
    namespace = {}
    exec(setup, namespace)      # noqa: S102 -- the literal above
    system, kw = namespace["system"], namespace["kw"]
    with Sweep(scheduler=cluster) as sweep:
        there = fault_table(system, sweep=sweep, **kw)
    assert here["rows"] == there["rows"] and len(here["rows"]) == 4
    assert here["runs"].keys() == there["runs"].keys()
    assert all((here["runs"][k] == there["runs"][k]).all() for k in here["runs"])


def test_stopping_table_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    """The stopping sweep and its "auto" comparison: the same loops, table and picks."""
    from fwfs_rt.studies.stopping import quick_config, run_stopping, table

    here = in_fresh_interpreter("from fwfs_rt.studies.stopping import quick_config, run_stopping\n"
                                "result = run_stopping(quick_config(workers=1))", tmp_path)
    there = run_stopping(quick_config(), scheduler=cluster)
    assert len(here.runs) == 12 and len(here.auto_runs) == 4
    assert _content(there.runs) == _content(here.runs)               # exact, in order
    assert _content(there.auto_runs) == _content(here.auto_runs)      # the seeing estimates too
    assert there.table.conditions == here.table.conditions
    assert table(there) == table(here)
