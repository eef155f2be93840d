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


# ---- the studies: compare-sensors, unseen-modes, nonlinear ------------------------------
# A small grid (N = 48, D = 12: separated pyramid images, the Zernike dot not needed) and
# few iterations keep each test to seconds; exact equality as above (every unit is a
# function of its task alone, its FFTW plans estimated).
STUDY_GRID = dict(N=48, D=12)


def test_compare_sensors_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    import numpy as np

    from fwfs_rt.studies import sensor_comparison as sc

    kw = dict(STUDY_GRID, rms=0.2, seed=3, iterations=15, names=["pyramid", "x_roof", "iquad"],
              progress=False)
    here = in_fresh_interpreter("from fwfs_rt.studies import sensor_comparison as sc\n"
                                f"r = sc.compare_sensors(workers=1, **{kw!r})\n"
                                "result = (r.errors, r.residuals)", tmp_path)
    there = sc.compare_sensors(scheduler=cluster, **kw)
    for what, ref in zip(("errors", "residuals"), here):
        got = getattr(there, what)
        assert got.keys() == ref.keys() == {"noise-free", "photon noise"}
        for noise in ref:
            assert list(got[noise]) == kw["names"]                      # task order
            for name in ref[noise]:
                assert np.array_equal(got[noise][name], ref[noise][name]), (what, noise, name)
    # the noise is drawn: the noisy case differs from the noise-free one
    assert not np.array_equal(there.errors["photon noise"]["pyramid"],
                              there.errors["noise-free"]["pyramid"])


def test_unseen_modes_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    import numpy as np

    from fwfs_rt.studies import unseen_modes as um

    kw = dict(STUDY_GRID, names=["x_roof", "iquad", "pyramid"], count=2, progress=False)
    here = in_fresh_interpreter("from fwfs_rt.studies import unseen_modes as um\n"
                                f"r = um.unseen_modes(workers=1, **{kw!r})\n"
                                "result = {k: getattr(r, k) for k in ('sigmas', 'modes', 'names', "
                                "'null_dimension', 'null_zernike', 'weakest_seen')}", tmp_path)
    there = um.unseen_modes(scheduler=cluster, **kw)
    assert there.null_dimension["x_roof"] == STUDY_GRID["D"] - 1      # the known answer
    for key, ref in here.items():
        got = getattr(there, key)
        assert list(got) == kw["names"], key
        for name in ref:
            if key in ("sigmas", "modes"):
                assert np.array_equal(got[name], ref[name]), (key, name)
            else:
                assert got[name] == ref[name], (key, name)


def test_nonlinear_on_a_local_cluster_equals_in_process(cluster, tmp_path):
    import numpy as np

    from fwfs_rt.studies import nonlinear as nl

    kw = dict(STUDY_GRID, rms_values=(0.1, 1.0, 2.0), iterations=20, seed=2, progress=False)
    here = in_fresh_interpreter("from fwfs_rt.studies import nonlinear as nl\n"
                                f"result = nl.nonlinear_regime(workers=1, **{kw!r}).errors", tmp_path)
    there = nl.nonlinear_regime(scheduler=cluster, **kw).errors
    assert there.keys() == here.keys() == set(nl.METHODS)
    for m in nl.METHODS:
        assert np.array_equal(there[m], here[m]), m
    assert there["linear"][0] < there["linear"][2]        # the points are the rms values'


def test_study_commands_on_an_existing_cluster(cluster, tmp_path, capsys):
    # each study's command line, given the cluster's address, writes the CSV that the
    # command writes in one process (--workers 1, run in a fresh interpreter: see
    # in_fresh_interpreter on FFTW's wisdom)
    grid = ["--N", "48", "--D", "12"]
    for argv, csv_name in ((["unseen-modes", "--modes", "2"], "unseen_modes.csv"),
                           (["nonlinear", "--rms", "0.5", "1.5", "--iterations", "10"], "nonlinear.csv"),
                           (["compare-sensors", "--N", "64", "--D", "16", "--iterations", "5"],
                            "sensor_comparison.csv")):
        argv = [argv[0], *grid, *argv[1:]]          # the last --N/--D given wins
        a, b = tmp_path / f"{argv[0]}-cluster", tmp_path / f"{argv[0]}-here"
        assert fwfs_rt.cli.main(argv + ["--scheduler", cluster.scheduler_address,
                                        "--output", str(a)]) == 0
        run = subprocess.run([sys.executable, "-m", "fwfs_rt", *argv, "--workers", "1",
                              "--output", str(b)], capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-3000:]
        assert (a / csv_name).read_text() == (b / csv_name).read_text(), argv[0]


# ---- the "done when": a cluster started by the distributed command line ---------
def _stop(proc) -> None:
    """End a process started by the test and the processes it spawned (its own session:
    its process group), politely first."""
    import os
    import signal

    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=20)


def test_e2e_table_on_a_cluster_of_the_dask_command_line_equals_in_process(in_process, tmp_path):
    """`dask scheduler` and `dask worker ADDRESS --nworkers 2 --nthreads 1` as separate
    processes (the README's two commands; ``python -m dask`` is the ``dask`` command),
    then ``fwfs-rt e2e --scheduler ADDRESS``: its CSV and table equal the one-process
    run's. The scheduler listens on this machine only and picks free ports itself
    (``--port 0``, ``--dashboard-address :0``) and writes its address to a scheduler
    file; every process started here is ended, also when the test fails."""
    import time

    dask = [sys.executable, "-m", "dask"]
    file = tmp_path / "scheduler.json"
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("scheduler", "worker")}
    procs = []
    try:
        procs.append(subprocess.Popen(dask + ["scheduler", "--host", "127.0.0.1", "--port", "0",
                                              "--dashboard-address", ":0", "--scheduler-file", str(file)],
                                      cwd=tmp_path,
                                      stdout=logs["scheduler"], stderr=subprocess.STDOUT,
                                      start_new_session=True))
        deadline = time.monotonic() + 120
        while not (file.is_file() and file.stat().st_size):
            assert procs[0].poll() is None, (tmp_path / "scheduler.log").read_text()
            assert time.monotonic() < deadline, "the scheduler wrote no address in 120 s"
            time.sleep(0.2)
        time.sleep(0.2)                             # the file is written in one go; be safe
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://")
        procs.append(subprocess.Popen(dask + ["worker", address, "--nworkers", "2", "--nthreads", "1",
                                              "--dashboard-address", ":0"], cwd=tmp_path,
                                      stdout=logs["worker"], stderr=subprocess.STDOUT,
                                      start_new_session=True))
        with distributed.Client(address, timeout=60, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=180)
            workers = client.scheduler_info()["workers"].values()
            assert [w["nthreads"] for w in workers] == [1, 1]
        out = tmp_path / "cluster"
        run = subprocess.run([sys.executable, "-m", "fwfs_rt", "e2e", "--quick", "--seeds", "1",
                              "--bands", "R", "--r0s", "0.097", "--scheduler", address,
                              "--output", str(out)], capture_output=True, text=True, timeout=900)
        assert run.returncode == 0, run.stderr[-3000:]
    finally:
        for p in reversed(procs):
            _stop(p)
        for f in logs.values():
            f.close()
    write_outputs(in_process, tmp_path / "local")
    assert (out / "e2e.csv").read_bytes() == (tmp_path / "local" / "e2e.csv").read_bytes()
    assert (out / "e2e_table.md").read_text() == (tmp_path / "local" / "e2e_table.md").read_text()


def _blas_threads(_task) -> list:
    from threadpoolctl import threadpool_info

    import numpy  # noqa: F401 -- loads the BLAS

    return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] in ("blas", "openmp")})


def _pools(_task) -> list:
    from threadpoolctl import threadpool_info

    return [(i["internal_api"], i["num_threads"], i["filepath"]) for i in threadpool_info()]


def test_work_units_are_single_threaded_here_and_on_workers(cluster):
    """A work unit sees one BLAS/OpenMP thread in this process as on the workers (the
    sweep limits the pools around every task; a worker's environment alone did not: a
    pool loaded there by earlier tasks ran 2 threads in the full suite): a BLAS on more
    threads sums in other orders (measured: the unseen-modes SVD at N = 128)."""
    with Sweep(workers=1) as sweep:
        assert sweep.map(_blas_threads, [0, 1]) == [[1], [1]]
    with Sweep(scheduler=cluster) as sweep:
        assert sweep.map(_blas_threads, [0, 1, 2]) == [[1], [1], [1]], sweep.map(_pools, [0, 1])
