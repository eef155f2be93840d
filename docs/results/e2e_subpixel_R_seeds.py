"""More paired seeds for the sub-pixel NOPE rows of the R band (README, "Six seeds for the
sub-pixel rows"): ``python docs/results/e2e_subpixel_R_seeds.py [--r0 0.097,...] OUTPUT_DIR``
runs the loops and writes e2e_subpixel_R_seeds.json and .md there (committed in docs/results/).

No retuning: every reconstructor's loop is the task dict of its stored seed-1 table run,
only the seed changed -- the subpixel model's steepest-descent float32 rows from
docs/results/e2e_subpixel_R_f32.json, its fixed-step rows from
docs/results/e2e_subpixel_R_f32_fixed.json, the MVM, mvm-og and fine2 NOPE at their per-r0
gains from docs/results/e2e_model2x_R139.json (its row-global PCuReD runs do not store
their loops' settings, so that row is not rerun here). Seeds 1 to 6 are run (300 steps, settle 100) on
the loops of docs/results/e2e_subpixel_R.py (its ``_one``: ``SUBPIXEL_DTYPE = "float32"``,
2 worker processes), seed by seed, so the table's six seeds all come from this code. Seeds
1 and 2 are also the stored runs: the outputs give each rerun's difference from its stored
Strehl (the MVM must reproduce bit for bit, else the script stops; the NOPE rows' stored
loops may predate a change in their code) and a second table with the stored seeds 1, 2
in place of the reruns, as the stored tables were made.

Runs are appended to OUTPUT_DIR/runs.json as they finish (a rerun skips the loops already
there), so ``--assemble OUTPUT_DIR`` writes the outputs from the loops run so far: an r0
enters the tables only when all its seeds of every kind are there.

Statistics over the n = 6 paired seeds: the mean of each row; the paired differences
per seed and their mean with its standard error s / sqrt(n) (s the sample standard
deviation of the differences, n - 1 in the denominator); the ratio of the means
subpixel / fine2 with the first-order (delta-method) standard error of a ratio of paired
means, s_d / sqrt(n) with d_i = (x_i - q y_i) / mean(y) and q the ratio.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time
from multiprocessing import Pool

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import e2e_subpixel_R as sub                                    # noqa: E402
from e2e_model2x_stages import RESULT_KEYS                      # noqa: E402
from fwfs_rt.sim.e2e import _split_row                          # noqa: E402

R0S = (0.097, 0.139, 0.157)          # the order they are run in
NEW_SEEDS = (3, 4, 5, 6)
SEEDS = (1, 2) + NEW_SEEDS
FINE2 = "mvm+nope (fine2 model)"
#: kind -> (stored file, how its table names the row)
KINDS = {"subpixel": "subpixel NOPE, steepest (float32)", "subpixel-fixed": "subpixel NOPE, fixed step (float32)",
         "mvm": "MVM", "mvm-og": "mvm-og", "fine2": "fine2 NOPE"}
#: The stored baselines of e2e_model2x_R139.json: kind -> its row there.
BASELINES = {"mvm": "mvm", "mvm-og": "mvm-og", "fine2": FINE2}
#: The kinds whose rerun must be bit for bit (their loops do not depend on SUBPIXEL_DTYPE).
EXACT = ("mvm",)


def _task_of(run: dict) -> dict:
    """A stored run's task: the run less what a run adds, its row name made a reconstructor."""
    t = {k: v for k, v in run.items() if k not in RESULT_KEYS}
    kind, model = _split_row(t["reconstructor"].removesuffix(" (per-r0 gain)"))
    if model != "detector" and model != t.get("model"):   # a row name that names its model
        raise ValueError(f"run: its row {run['reconstructor']!r} and its model {t.get('model')!r} disagree")
    t["reconstructor"] = kind
    return t


_STORED: dict = {}


def stored() -> dict:
    """(kind, r0, seed) -> the stored table run (seeds 1, 2)."""
    if _STORED:
        return _STORED
    out = _STORED
    f32 = json.loads((HERE / "e2e_subpixel_R_f32.json").read_text())
    fixed = json.loads((HERE / "e2e_subpixel_R_f32_fixed.json").read_text())
    for r in f32["runs"]:
        if r["steps"] == 300 and r["prior"] == f32["prior"] and r["gain"] == f32["best_gain"][str(r["r0"])] \
                and r.get("nope_step") is None:
            out[("subpixel", r["r0"], r["seed"])] = r
    for r in fixed["runs"]:
        g, st = fixed["best"][str(r["r0"])] if str(r["r0"]) in fixed["best"] else (None, None)
        if r["steps"] == 300 and r["prior"] == fixed["prior"] and r["gain"] == g and r.get("nope_step") == st:
            out[("subpixel-fixed", r["r0"], r["seed"])] = r
    for r in json.loads((HERE / "e2e_model2x_R139.json").read_text())["runs"]:
        for kind, row in BASELINES.items():
            if r["reconstructor"] == f"{row} (per-r0 gain)":
                out[(kind, r["r0"], r["seed"])] = r
    # the stored tables' values must be these runs'
    for row in f32["table"]:
        for seed, v in row["subpixel"].items():
            assert out[("subpixel", row["r0"], int(seed))]["strehl"] == v
    for row in fixed["table"]:
        for seed, v in row["subpixel_fixed"].items():
            assert out[("subpixel-fixed", row["r0"], int(seed))]["strehl"] == v
    for key in [(k, r0, s) for k in KINDS for r0 in R0S for s in (1, 2)]:
        if key not in out:
            raise RuntimeError(f"the stored run {key} is missing")
    return out


def tasks_for(r0s) -> list:
    """Per r0, seed by seed: each kind's stored seed-1 loop with the seed set to 1 (the
    check, first), 2, ..., 6."""
    st = stored()
    out = []
    for r0 in r0s:
        base = {k: _task_of(st[(k, r0, 1)]) for k in KINDS}
        out += [dict(base[k], seed=s) for s in SEEDS for k in KINDS]
    return out


def _kind(t) -> str:
    if t["model"] == "subpixel":
        return "subpixel-fixed" if t.get("nope_step") is not None else "subpixel"
    return {"mvm+nope": "fine2"}.get(t["reconstructor"], t["reconstructor"])


def _key(t) -> str:
    return json.dumps({k: v for k, v in t.items() if k not in RESULT_KEYS + ("wall", "check")}, sort_keys=True,
                      default=float)


def _one(task):
    t0 = time.perf_counter()
    r = sub._one(task, "float32")
    return dict(r, nope=None, wall=time.perf_counter() - t0)


def run(tasks, out: pathlib.Path) -> list:
    path = out / "runs.json"
    runs = json.loads(path.read_text()) if path.exists() else []
    have = {_key(r) for r in runs}
    todo = [t for t in tasks if _key(t) not in have]
    print(f"{len(todo)} loops to run ({len(tasks) - len(todo)} already in {path})", flush=True)
    with Pool(2) as pool:
        for r in pool.imap(_one, todo, chunksize=1):
            runs.append(r)
            path.write_text(json.dumps(runs, default=str))
            print(f"{_kind(r)} r0 {r['r0']} seed {r['seed']}: {r['strehl']!r} ({r['wall']:.0f} s)", flush=True)
            if r["seed"] in (1, 2) and _kind(r) in EXACT:
                want = stored()[(_kind(r), r["r0"], r["seed"])]["strehl"]
                if r["strehl"] != want:
                    raise SystemExit(f"{_kind(r)} at {r['r0']}: seed 1 gives {r['strehl']!r}, stored {want!r}: "
                                     "the stored loops do not reproduce with this code")
    return runs


def _se(x) -> float:
    x = np.asarray(x, float)
    return float(np.std(x, ddof=1) / np.sqrt(len(x)))


def ratio(x, y) -> tuple:
    """mean(x) / mean(y) of paired samples and its first-order standard error."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    q = x.mean() / y.mean()
    return float(q), _se((x - q * y) / y.mean())


PAIRS = [(a, b) for a in ("subpixel", "subpixel-fixed") for b in ("mvm", "fine2")] + \
    [("subpixel", "mvm-og")]
SHORT = {"subpixel": "steepest", "subpixel-fixed": "fixed", "mvm": "MVM", "mvm-og": "mvm-og", "fine2": "fine2"}


def stats(v: dict) -> dict:
    """The statistics of one r0's paired seeds, v: kind -> Strehl per seed (SEEDS' order)."""
    row = dict(strehl=v, mean={k: float(np.mean(v[k])) for k in KINDS}, se={k: _se(v[k]) for k in KINDS})
    for a, b in PAIRS:
        d = [x - y for x, y in zip(v[a], v[b])]
        row[f"{a} - {b}"] = dict(per_seed=d, mean=float(np.mean(d)), se=_se(d))
    for a in ("subpixel", "subpixel-fixed"):
        q, se = ratio(v[a], v["fine2"])
        row[f"{a} / fine2"] = dict(ratio=q, se=se)
    return row


def _summary(rows: dict) -> list:
    lines = ["| r0 | " + " | ".join(KINDS.values()) + " | " + " | ".join(f"{SHORT[a]} - {SHORT[b]}" for a, b in PAIRS)
             + " | steepest / fine2 | fixed / fine2 |", "|---|" + "---|" * (len(KINDS) + len(PAIRS) + 2)]
    for r0, row in rows.items():
        lines.append(f"| {100 * r0:.1f} cm | " + " | ".join(f"{row['mean'][k]:.4f}" for k in KINDS) + " | "
                     + " | ".join(f"{row[f'{a} - {b}']['mean']:+.4f} +- {row[f'{a} - {b}']['se']:.4f}"
                                  for a, b in PAIRS) + " | "
                     + " | ".join(f"{row[f'{a} / fine2']['ratio']:.3f} +- {row[f'{a} / fine2']['se']:.3f}"
                                  for a in ("subpixel", "subpixel-fixed")) + " |")
    return lines


def write(out: pathlib.Path) -> None:
    runs = json.loads((out / "runs.json").read_text())
    st = stored()
    new = {(_kind(r), r["r0"], r["seed"]): r for r in runs}
    r0s = [r0 for r0 in R0S if all((k, r0, s) in new for k in KINDS for s in SEEDS)]
    rerun, mixed = {}, {}
    per_seed = ["| r0 | seed | " + " | ".join(KINDS.values()) + " | "
                + " | ".join(f"{SHORT[a]} - {SHORT[b]}" for a, b in PAIRS) + " |",
                "|---|---|" + "---|" * (len(KINDS) + len(PAIRS))]
    for r0 in r0s:
        v = {k: [new[(k, r0, s)]["strehl"] for s in SEEDS] for k in KINDS}
        rerun[r0] = dict(stats(v), r0=r0, seeds=list(SEEDS))
        w = {k: [(st if s in (1, 2) else new)[(k, r0, s)]["strehl"] for s in SEEDS] for k in KINDS}
        mixed[r0] = dict(stats(w), r0=r0, seeds=list(SEEDS))
        for i, s in enumerate(SEEDS):
            per_seed.append(f"| {100 * r0:.1f} cm | {s} | " + " | ".join(f"{v[k][i]:.4f}" for k in KINDS) + " | "
                            + " | ".join(f"{rerun[r0][f'{a} - {b}']['per_seed'][i]:+.4f}" for a, b in PAIRS) + " |")
    check = ["| r0 | seed | " + " | ".join(f"{x}: rerun - stored" for x in KINDS.values()) + " |",
             "|---|---|" + "---|" * len(KINDS)]
    checks = []
    for r0 in R0S:
        for s in (1, 2):
            if all((k, r0, s) in new for k in KINDS):
                d = {k: new[(k, r0, s)]["strehl"] - st[(k, r0, s)]["strehl"] for k in KINDS}
                checks.append(dict(r0=r0, seed=s, rerun_minus_stored=d))
                check.append(f"| {100 * r0:.1f} cm | {s} | " + " | ".join(
                    "0 (bit for bit)" if d[k] == 0 else f"{d[k]:+.2e}" for k in KINDS) + " |")
    walls = [r["wall"] for r in runs if "wall" in r]
    missing = [r0 for r0 in R0S if r0 not in r0s]
    md = ["# Sub-pixel NOPE rows, R band, six paired seeds (docs/results/e2e_subpixel_R_seeds.py)", "",
          "Strehl (K band), 300 steps (settle 100), seeds 1-6 paired across rows. No retuning: every loop is its "
          "stored seed-1 table run's task dict with only the seed changed -- steepest descent from "
          "docs/results/e2e_subpixel_R_f32.json, the fixed step from docs/results/e2e_subpixel_R_f32_fixed.json, "
          "the MVM, mvm-og and fine2 NOPE at their per-r0 gains from "
          "docs/results/e2e_model2x_R139.json. The subpixel "
          "loops on the C++ core's float32 form. Means over the 6 seeds; paired differences as mean +- standard "
          "error (s / sqrt(6)); ratios of the 6-seed means +- their first-order standard error.", "",
          "## All six seeds run with this code (the table)", "", *_summary(rerun), "",
          "## Seeds 1, 2 from the stored runs, 3-6 run here", "",
          "Mixes two code versions for the rows whose stored loops do not reproduce (see the check below).", "",
          *_summary(mixed), "", "## Per seed (this code)", "", *per_seed, "",
          "## Check: the stored seeds rerun here", "", *check, "",
          (f"Loops run: {len(walls)}; wall per loop (2 worker processes on a shared 2-core machine) median "
           f"{np.median(walls):.0f} s, range {min(walls):.0f}-{max(walls):.0f} s." if walls else ""),
          *(["", "Not run (time): " + ", ".join(f"{100 * r0:.1f} cm" for r0 in missing) + "."] if missing else [])]
    (out / "e2e_subpixel_R_seeds.md").write_text("\n".join(md) + "\n")
    (out / "e2e_subpixel_R_seeds.json").write_text(json.dumps(
        dict(seeds=list(SEEDS), table=list(rerun.values()), stored_seeds_1_2=list(mixed.values()), checks=checks,
             not_run=missing, runs=runs), indent=1, default=str))
    print("\n".join(md))


def main() -> None:
    args = sys.argv[1:]
    r0s = R0S
    if args[:1] == ["--r0"] and len(args) >= 2:
        try:
            r0s = tuple(float(x) for x in args[1].split(","))
        except ValueError:
            r0s = ()
        if not r0s or any(r0 not in R0S for r0 in r0s):
            raise SystemExit(f"--r0: expected comma-separated r0 in metres among {R0S}, got {args[1]!r}")
        args = args[2:]
    if args[:1] == ["--assemble"] and len(args) == 2:
        write(pathlib.Path(args[1]))
        return
    if len(args) != 1:
        raise SystemExit("usage: python docs/results/e2e_subpixel_R_seeds.py [--r0 R0,...] OUTPUT_DIR | "
                         "--assemble OUTPUT_DIR")
    out = pathlib.Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    run(tasks_for(r0s), out)
    write(out)
    print(f"wall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
