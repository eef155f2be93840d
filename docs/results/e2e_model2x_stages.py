"""The stages the 2x-model result scripts share (docs/results/e2e_model2x_139.py,
e2e_model2x_K139.py, e2e_model2x_R120.py, e2e_model2x_K97.py, e2e_detector_K.py): the
loops' settings, the per-r0 gain retuning, the table's tasks, one run per distinct loop, the
rows' naming, the check that a stored tuning reproduces, :func:`add_r0` -- one more r0
added to a stored 2x-model table by the same procedure -- and :func:`add_row` -- one more
reconstructor added to a stored table's linear rows by the same procedure.

A loop depends on its task alone (:mod:`fwfs_rt.cluster`), so a stored result's tuning
stages need not run again: a script reads the stored tuned values, reruns one of their
tuning loops as a check, and runs only what the stored file lacks.
"""

import json
import pathlib
import time

from fwfs_rt.cluster import Sweep
from fwfs_rt.sim.e2e import E2EConfig, E2EResult, _Loops, _split_row, _tune, per_r0, write_outputs

HERE = pathlib.Path(__file__).resolve().parent
#: What a run adds to its task (the rest of a stored run is its task).
RESULT_KEYS = ("strehl", "marechal", "residual_rms", "open_loop_rms", "seconds", "nope", "og_updates")


def _key(task):
    return json.dumps({k: v for k, v in task.items() if k not in ("name", "per_r0")}, sort_keys=True, default=float)


def loop_settings(cfg):
    """The settings every loop of the e2e run shares (run_e2e's), and those of its tuning loops."""
    base = dict(photons=cfg.photons, read_noise=cfg.read_noise, background=cfg.background, regularisation=1e-2,
                iterations=5, prior=0.1, calibration=cfg.calibration, og_amplitude=cfg.og_amplitude,
                og_window=cfg.og_window)
    return base, dict(base, seed=cfg.tuning_seed, steps=cfg.tuning_steps, settle=cfg.tuning_settle)


def spec_maker(tuned, band, tune, iterations):
    """spec_base(name, r0): the per-r0 gain-tuning loop of reconstructor `name` (its tuned
    values but the gain), a NOPE row on its row's model (fine2 for ROW, the detector model
    for "mvm+nope"), the linear ones with `iterations`."""
    def spec_base(name, r0):
        p = {k: v for k, v in tuned[band][name].items() if k not in ("gain", "edge")}
        kind, model = _split_row(name)
        if kind.endswith("+nope"):
            return dict(tune, band=band, r0=r0, reconstructor=kind, name=name, model=model, per_r0=True, **p)
        return dict(tune, band=band, r0=r0, reconstructor=name, name=name, iterations=iterations, per_r0=True, **p)
    return spec_base


def retune_gains(executor, cfg, band, names, r0, spec_base, gain_per_r0, edges_per_r0, grids=None,
                 expansions=None):
    """Stage 1: every reconstructor of `names` retuned in gain at `r0` on the tuning seed
    (the grid grown past an edge as run_e2e does); records the chosen gains and edges and
    returns the tuning loops. r0: one r0, or a tuple of them (their searches in one sweep,
    each grown on its own). grids: name -> its gain grid (default: every name on
    ``cfg.r0_gains``); expansions: how often a grid may grow (default ``cfg.expansions``)."""
    grids = grids or {}
    r0s = r0 if isinstance(r0, tuple) else (r0,)
    specs = [dict(band=band, name=name, r0=x, grid={"gain": grids.get(name, cfg.r0_gains)},
                  base=spec_base(name, x)) for x in r0s for name in names]
    runs = _tune(specs, cfg.expansions if expansions is None else expansions, True,
                 "tuning per r0 at " + ", ".join(f"{x * 100:.1f}" for x in r0s) + " cm", executor)
    for s in specs:
        gain_per_r0[s["name"]][band][s["r0"]] = s["best"]["gain"]
        edges_per_r0[s["name"]][band][s["r0"]] = bool(s["edge"])
    return runs


def table_tasks(table, band, r0, seeds, names, tuned, gain_per_r0, extra=lambda name, task: []):
    """The table's loops at `r0`: per seed and reconstructor its tuned row and its per-r0
    gain row, then what `extra(name, task)` adds after them."""
    tasks = []
    for seed in seeds:
        for name in names:
            kind, model = _split_row(name)
            p = {k: v for k, v in tuned[band][name].items() if k != "edge"}
            t = dict(table, band=band, r0=r0, seed=seed, reconstructor=kind, model=model, **p)
            tasks += [dict(t, name=name), dict(t, name=per_r0(name), gain=gain_per_r0[name][band][r0])]
            tasks += extra(name, t)
    return tasks


def run_unique(executor, tasks):
    """Runs each distinct loop of `tasks` once (a per-r0 row equal to its tuned row in every
    parameter is the same loop) and returns the runs in the tasks' order, each named by its
    task, with the number of loops run."""
    unique = {}
    for t in tasks:
        unique.setdefault(_key(t), t)
    done = dict(zip(unique, executor.map(list(unique.values()), True, "table")))
    return [dict(done[_key(t)], name=t["name"]) for t in tasks], len(unique)


def named(runs, table=True):
    """The runs with their row's name as their reconstructor (the form of e2e.json); table
    runs also lose the per-r0 flag that tuning runs keep."""
    for r in runs:
        r["reconstructor"] = r.pop("name", r["reconstructor"])
        if table:
            r.pop("per_r0", None)
    return runs


def stored_run(runs, task):
    """The first stored run of `task` among `runs` (the loop alone: its row's name or the
    per-r0 flag of a tuning loop change nothing in it), or a ValueError naming the task."""
    want = {k: v for k, v in task.items() if k not in ("name", "reconstructor", "per_r0")}
    names = {task["name"], per_r0(task["name"])}
    hits = [r for r in runs if r["reconstructor"] in names and all(k in r and r[k] == v for k, v in want.items())]
    if not hits:
        raise ValueError(f"task: no stored run of {task!r}")
    return hits[0]


def check_stored(executor, stored_runs, checks, script):
    """Reruns stored loops, `checks` a list of (task, tol), in one sweep and raises
    SystemExit (naming `script`, which makes them again) unless each Strehl is within its
    tol of the stored one (tol 1e-12: bit for bit); returns the new runs."""
    tasks = [t for t, _ in checks]
    runs = executor.map(tasks, True, "check: stored tuning loops")
    for (task, tol), r in zip(checks, runs):
        want = stored_run(stored_runs, task)["strehl"]
        print(f"check {task['name']} at {task['r0'] * 100:.1f} cm, gain {task['gain']}: {r['strehl']!r} "
              f"stored {want!r}")
        if abs(r["strehl"] - want) > tol:
            raise SystemExit(f"the stored tuning does not reproduce with this code: rerun {script} instead")
    return runs


def table_stage(executor, cfg, band, r0, names, tuned, gain_per_r0, seconds, extra=lambda name, task: []):
    """Stage 2: the table's loops at `r0` (:func:`table_tasks`, each distinct loop once),
    timed into `seconds`; returns the runs named by their rows and the number of loops run."""
    t0 = time.perf_counter()
    base, _ = loop_settings(cfg)
    table = dict(base, steps=cfg.steps, settle=cfg.settle)
    runs, n_table = run_unique(executor, table_tasks(table, band, r0, cfg.seeds, names, tuned, gain_per_r0, extra))
    seconds["table"] = time.perf_counter() - t0
    return named(runs), n_table


def finish(cfg, tuned, gain_per_r0, edges_per_r0, runs, tuning_runs, seconds, out) -> E2EResult:
    """The result written to `out` (e2e.*), its table and stage times printed."""
    res = E2EResult(config=cfg, tuned=tuned, gain_per_r0=gain_per_r0, runs=runs, seconds=seconds,
                    tuning_runs=tuning_runs, edges_per_r0=edges_per_r0)
    write_outputs(res, out)
    print(res.table())
    print("seconds:", json.dumps(seconds))
    return res


def config_from(stored: dict, **changes) -> E2EConfig:
    """The E2EConfig of a stored e2e.json's ``config``, with `changes`."""
    from fwfs_rt.sim.loop import Telescope

    c = dict(stored)
    c["telescope"] = Telescope(**c["telescope"])
    c = {k: tuple(v) if isinstance(v, list) else v for k, v in c.items()}
    return E2EConfig(**dict(c, **changes))


def per_band(table: dict, band: str) -> dict:
    """gain_per_r0 / edges_per_r0 of a stored e2e.json at `band`, keyed by float r0."""
    return {k: {band: {float(r0): g for r0, g in v[band].items()}} for k, v in table.items()}


def add_r0(stored: str, band: str, r0_new: float, names: tuple, grids: dict, expansions: int, out: str,
           workers: int = 2, executor=None) -> E2EResult:
    """One more r0 in the stored 2x-model table `stored` (a file of docs/results, the form
    of e2e.json), by the procedure that made its rows:

    0. the stored tuning at the tuning r0 is reused; checked by rerunning its MVM tuning loop
       at the tuned gain, which must give the stored Strehl bit for bit;
    1. every reconstructor of `names` retuned in gain at `r0_new` on the tuning seed, over
       its grid of `grids` (name -> gains), grown past an edge up to `expansions` times
       (the table flags an optimum still on an edge);
    2. the table at `r0_new`: seeds paired, each reconstructor at its tuned gain and at its
       per-r0 gain (one loop where they are equal);

    merged with the stored rows, written to `out` (e2e.*). executor: the loops' executor
    (default: a local Sweep of `workers`)."""
    prev = json.loads((HERE / stored).read_text())
    pc = prev["config"]
    if r0_new in pc["r0s"]:
        raise ValueError(f"r0_new: {r0_new} is already a row of {stored}")
    r0s = tuple(sorted(set(pc["r0s"]) | {r0_new}, reverse=True))
    cfg = config_from(pc, r0s=r0s, workers=workers)
    tuned = prev["tuned"]
    gain_per_r0, edges_per_r0 = per_band(prev["gain_per_r0"], band), per_band(prev["edges_per_r0"], band)
    spec_base = spec_maker(tuned, band, loop_settings(cfg)[1], cfg.iterations[band])

    seconds, new_tuning = {}, []
    executor = executor or _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        t0 = time.perf_counter()
        check = dict(spec_base("mvm", cfg.tuning_r0), gain=tuned[band]["mvm"]["gain"])
        new_tuning += check_stored(executor, prev["tuning_runs"], [(check, 1e-12)], f"the script of {stored}")
        seconds["check"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        new_tuning += retune_gains(executor, cfg, band, names, r0_new, spec_base, gain_per_r0, edges_per_r0,
                                   grids=grids, expansions=expansions)
        seconds[f"tuning per r0 at {r0_new * 100:.1f} cm"] = time.perf_counter() - t0

        runs, n_table = table_stage(executor, cfg, band, r0_new, names, tuned, gain_per_r0, seconds)
    finally:
        executor.close()
    named(new_tuning, table=False)
    seconds["loops run"] = len(new_tuning) + n_table
    return finish(cfg, tuned, gain_per_r0, edges_per_r0, prev["runs"] + runs, prev["tuning_runs"] + new_tuning,
                  seconds, out)


def add_row(stored: str, band: str, name: str, tuned_row: dict, linear: tuple, grids: dict, expansions: int,
            check: dict, out: str, workers: int = 2, executor=None, tuning_runs: tuple = ()) -> E2EResult:
    """One more reconstructor, `name` (a NOPE row: "mvm+nope" for the detector model), next
    to the linear rows `linear` of the stored table `stored` (a file of docs/results, the form
    of e2e.json), at every r0 of that table, by the procedure that made its rows:

    0. the stored linear rows are reused (their loops depend on their tasks alone); checked
       by rerunning the stored loop `check` (a task of its runs or tuning runs: a dict of
       name, r0, gain), which must give the stored Strehl bit for bit;
    1. `name` at its tuned values `tuned_row` (gain, prior, iterations, regularisation,
       edge: chosen at the tuning r0 on the tuning seed) keeps its tuned gain at the tuning
       r0 and is retuned in gain at every other r0 on the tuning seed, over ``grids[name]``
       grown past an edge up to `expansions` times (all r0s in one sweep);
    2. its table at every r0: seeds paired, at its tuned gain and at its per-r0 gain (one
       loop where they are equal);

    written to `out` (e2e.*) with the stored rows of `linear` (and their tuned values and
    per-r0 gains). executor: the loops' executor (default: a local Sweep of `workers`; closed
    at the end). tuning_runs: the loops that chose `tuned_row` when the caller ran them
    (written first among the output's tuning runs, counted among its loops run)."""
    prev = json.loads((HERE / stored).read_text())
    pc = prev["config"]
    kind, model = _split_row(name)
    if not kind.endswith("+nope"):
        raise ValueError(f"name: expected a NOPE row (e.g. 'mvm+nope'), got {name!r}")
    missing = [k for k in ("gain", "prior", "iterations", "regularisation") if k not in tuned_row]
    if missing:
        raise ValueError(f"tuned_row: expected the keys gain, prior, iterations, regularisation; missing {missing}")
    r0s = tuple(pc["r0s"])
    cfg = config_from(pc, reconstructors=tuple(linear) + (kind,), models=(model,), model_calibrated=(),
                      retune_per_r0=tuple(linear) + (name,), r0_gains=tuple(grids[name]), workers=workers)
    tuned = {band: dict({k: prev["tuned"][band][k] for k in linear}, **{name: dict(tuned_row)})}
    gain_per_r0 = {k: per_band({k: prev["gain_per_r0"][k]}, band)[k] for k in linear}
    edges_per_r0 = {k: per_band({k: prev["edges_per_r0"][k]}, band)[k] for k in linear}
    gain_per_r0[name] = {band: {cfg.tuning_r0: tuned_row["gain"]}}
    edges_per_r0[name] = {band: {cfg.tuning_r0: bool(tuned_row.get("edge"))}}
    spec_base = spec_maker(tuned, band, loop_settings(cfg)[1], cfg.iterations[band])
    keep = set(linear) | {per_r0(k) for k in linear}
    old_runs = [r for r in prev["runs"] if r["band"] == band and r["reconstructor"] in keep]

    seconds, new_tuning = {}, list(tuning_runs)
    executor = executor or _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        t0 = time.perf_counter()
        task = dict(spec_base(check["name"], check["r0"]), gain=check["gain"])
        new_tuning += check_stored(executor, prev["runs"] + prev["tuning_runs"], [(task, 1e-12)],
                                   f"the script of {stored}")
        seconds["check"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        others = tuple(r0 for r0 in r0s if r0 != cfg.tuning_r0)
        new_tuning += retune_gains(executor, cfg, band, (name,), others, spec_base, gain_per_r0, edges_per_r0,
                                   grids=grids, expansions=expansions)
        seconds["tuning per r0"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        base, _ = loop_settings(cfg)
        table = dict(base, steps=cfg.steps, settle=cfg.settle)
        tasks = [t for r0 in r0s for t in table_tasks(table, band, r0, cfg.seeds, (name,), tuned, gain_per_r0)]
        runs, n_table = run_unique(executor, tasks)
        seconds["table"] = time.perf_counter() - t0
    finally:
        executor.close()
    named(new_tuning, table=False)
    seconds["loops run"] = len(new_tuning) + n_table
    return finish(cfg, tuned, gain_per_r0, edges_per_r0, old_runs + named(runs), new_tuning, seconds, out)
