"""The e2e rows at the paper's scale (README, "The paper's scale: `fwfs-rt e2e --elt`"):

    python docs/results/e2e_elt.py R|K OUTPUT_DIR [--r0s 0.097 0.139] [--steps 200]
        [--tuning-steps 150] [--seeds 1 2] [--workers 2] [--cache DIR]

writes e2e_elt_<band>_r0_<cm>.json after every r0 and e2e_elt_<band>.{csv,md,png} from
all the r0s' JSON in OUTPUT_DIR (so runs of single r0s add up, and a run cut short keeps
the rows it finished; ``--combine`` only rebuilds them) for ``Telescope.elt()`` (37 m, 74 x 74, 4,453
actuators, 800^2 truth grid) against the fair baselines: the instrument-calibrated
full-frame MVM and MVM+NOPE on the detector model. Each r0 is its own experiment
(:func:`fwfs_rt.sim.e2e.run_e2e`) tuned at that r0 on seed 0 (apart from the table's
seeds): the MVM's gain and NOPE's gain each on a small grid around the scaled runs'
optimum (docs/results/e2e_fair_*.md), the grids not grown (an optimum on an edge is
flagged `*`), the regularisation and prior those of the scaled runs; then the table's
seeds, paired. The calibration is made once (push-pull split over the workers,
assembled, cached in `--cache` with the regularised inverses) and the atmosphere uses
the FFT screens (``screens="fft"``).
"""

import argparse
import csv
import json
import os
import pathlib
import sys
import time

from fwfs_rt.sim.e2e import E2EConfig, run_e2e
from fwfs_rt.sim.loop import Telescope

#: Per band: the r0s, the MVM's and NOPE's gain grids around the scaled runs' optima
#: (R: MVM 1.0 at 15.7 cm, 1.4 at 9.7 cm, NOPE 0.229; K: MVM 0.84, NOPE 0.45), the
#: scaled runs' regularisation and prior.
BANDS = {
    "R": dict(r0s=(0.097, 0.139), gains=(0.7, 1.0, 1.4, 2.0), nope_gains=(0.16, 0.23, 0.32, 0.45),
              regularisations=(3e-2,), priors=(0.1,)),
    "K": dict(r0s=(0.157,), gains=(0.45, 0.6, 0.84, 1.2), nope_gains=(0.3, 0.45, 0.6),
              regularisations=(1e-2,), priors=(0.1,)),
}


def figure(results, path) -> None:
    """Strehl of each reconstructor per r0 (each seed a dot, the mean a bar)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    names = ["mvm", "mvm+nope"]
    for j, res in enumerate(results):
        r0 = res.config.r0s[0]
        band = res.config.bands[0]
        for k, name in enumerate(names):
            s = res.strehl(band, r0, name)
            x = j + (k - 0.5) * 0.35
            ax.bar(x, s.mean(), width=0.33, color=f"C{k}", alpha=0.6, label=name if j == 0 else None)
            ax.plot([x] * len(s), s, "k.", ms=6)
    ax.set_xticks(range(len(results)), [f"{r.config.r0s[0] * 100:.1f} cm" for r in results])
    ax.set_xlabel("r0 at 500 nm")
    ax.set_ylabel("long-exposure Strehl (K band)")
    ax.set_title(f"ELT scale (37 m, 74 x 74), {results[0].config.bands[0]}-band sensing")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def load(path) -> "E2EResult":
    """An E2EResult from the JSON of one r0's run (``E2EResult.to_json``)."""
    from fwfs_rt.sim.e2e import E2EResult

    j = json.loads(pathlib.Path(path).read_text())
    c = dict(j["config"])
    c["telescope"] = Telescope(**c["telescope"])
    cfg = E2EConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()})
    return E2EResult(config=cfg, tuned=j["tuned"], gain_per_r0={}, runs=j["runs"], seconds=j["seconds"],
                     tuning_runs=j["tuning_runs"], edges_per_r0={})


def combine(out: pathlib.Path, band: str) -> list:
    """e2e_elt_<band>.{csv,md,png} from every r0's JSON in `out` (e2e_elt_<band>_r0_*.json)."""
    parts = sorted(out.glob(f"e2e_elt_{band}_r0_*.json"))
    results = [load(p) for p in parts]
    results.sort(key=lambda r: r.config.r0s[0])
    keys = ["band", "r0", "reconstructor", "seed", "calibration", "model", "gain", "regularisation", "prior",
            "iterations", "steps", "settle", "strehl", "marechal", "residual_rms", "open_loop_rms"]
    with open(out / f"e2e_elt_{band}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for res in results:
            w.writerows(res.runs)
            w.writerows(dict(r, reconstructor=f"tuning: {r['reconstructor']}") for r in res.tuning_runs)
    lines = [f"# e2e at the paper's scale, {band}-band sensing", "",
             "Telescope.elt(): 37 m, 74 x 74, 4,453 actuators, 160^2 detector, truth oversampled 5x "
             "(800^2), FFT screens; the instrument-calibrated full-frame MVM and MVM+NOPE on the "
             "detector model. Each r0 is its own run, tuned at that r0 on seed 0 (grids not grown: "
             "`*` marks an optimum on its grid's edge), then the table's seeds, paired.", ""]
    for res, p in zip(results, sorted(parts, key=lambda q: load(q).config.r0s[0])):
        meta = json.loads(p.read_text()).get("run", {})
        c = res.config
        lines += [f"## r0 = {c.r0s[0] * 100:.1f} cm", "",
                  f"`{meta.get('command', '')}` ({meta.get('wall_s', 0) / 60:.0f} min wall, {c.workers} workers, "
                  f"{meta.get('machine', 'a loaded 2-core machine')}). Table: seeds {list(c.seeds)}, {c.steps} steps ({c.settle} "
                  f"settling); tuning on seed {c.tuning_seed}, {c.tuning_steps} steps ({c.tuning_settle} "
                  "settling).", "", res.table(), "",
                  "Every loop (the residual and the open loop: rms over the pupil at 2.2 um [rad], "
                  "after the settling steps):", "",
                  "| loop | seed | reconstructor | gain | Strehl | Marechal | residual rms | open-loop rms |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {what} | {r['seed']} | {r['reconstructor']} | {r['gain']:g} | {r['strehl']:.3f} | "
                  f"{r['marechal']:.3f} | {r['residual_rms']:.2f} | {r['open_loop_rms']:.2f} |"
                  for what, rs in (("tuning", res.tuning_runs), ("table", res.runs)) for r in rs]
        per = res.seconds.get("per step", {})
        lines += ["", f"Time per step [ms] (mean over the table's loops, {meta.get('machine', 'loaded machine')}): "
                  + "; ".join(
            f"{name}: " + ", ".join(f"{k} {v * 1e3:.0f}" for k, v in parts_.items()) for name, parts_ in per.items()),
                  "", "Stages [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in res.seconds.items() if k != "per step"),
                  ""]
    (out / f"e2e_elt_{band}.md").write_text("\n".join(lines) + "\n")
    figure(results, out / f"e2e_elt_{band}.png")
    return results


def write(res, out: pathlib.Path, band: str, wall: float, load: float) -> None:
    """One r0's JSON (with the command, wall time and the machine's load average before the
    run), then the combined files."""
    out.mkdir(parents=True, exist_ok=True)
    r0 = res.config.r0s[0]
    j = res.to_json()
    j["run"] = {"command": "python docs/results/e2e_elt.py " + " ".join(sys.argv[1:]), "wall_s": wall,
                "machine": f"load average {load:.1f} before the run, on 2 cores"}
    (out / f"e2e_elt_{band}_r0_{r0 * 100:.1f}.json").write_text(json.dumps(j, indent=1, default=float))
    combine(out, band)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("band", choices=sorted(BANDS))
    ap.add_argument("output", type=pathlib.Path)
    ap.add_argument("--r0s", type=float, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--tuning-steps", type=int, default=150)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=str(pathlib.Path.home() / ".cache" / "fwfs_rt" / "calibration"))
    ap.add_argument("--gains", type=float, nargs="+", default=None, help="the MVM's gain grid (default: the band's)")
    ap.add_argument("--nope-gains", type=float, nargs="+", default=None,
                    help="MVM+NOPE's gain grid (default: the band's)")
    ap.add_argument("--combine", action="store_true", help="only rebuild the combined files from the r0s' JSON")
    ap.add_argument("--smoke", action="store_true", help="a 4 m, 8 x 8 telescope instead (a smoke test of the script)")
    args = ap.parse_args()
    telescope = Telescope(diameter=4.0, subapertures=8, os=4) if args.smoke else Telescope.elt()
    if args.combine:
        combine(args.output, args.band)
        return
    spec = dict(BANDS[args.band])
    if args.gains:
        spec["gains"] = tuple(args.gains)
    if args.nope_gains:
        spec["nope_gains"] = tuple(args.nope_gains)
    r0s = tuple(args.r0s) if args.r0s else spec.pop("r0s")
    spec.pop("r0s", None)
    for r0 in r0s:
        t0, load = time.time(), os.getloadavg()[0]
        cfg = E2EConfig(telescope=telescope, bands=(args.band,), r0s=(r0,), tuning_r0=r0,
                        reconstructors=("mvm", "mvm+nope"), model_calibrated=(), retune_per_r0=(),
                        seeds=tuple(args.seeds), tuning_seed=0, steps=args.steps, settle=min(60, args.steps // 3),
                        tuning_steps=args.tuning_steps, tuning_settle=min(50, args.tuning_steps // 3),
                        expansions=0, workers=args.workers, calibration_cache=args.cache, screens="fft", **spec)
        print(f"[{time.strftime('%H:%M:%S')}] {args.band} r0 = {r0 * 100:.1f} cm: start", flush=True)
        res = run_e2e(cfg, progress=True)
        print(res.table(), flush=True)
        print(f"[{time.strftime('%H:%M:%S')}] stages [s]: "
              + json.dumps({k: v for k, v in res.seconds.items() if k != "per step"}), flush=True)
        write(res, args.output, args.band, time.time() - t0, load)
        print(f"[{time.strftime('%H:%M:%S')}] wall {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
