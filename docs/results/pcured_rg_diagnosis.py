"""Why row-global PCuReD (``pcured-rg``) loses to the tuned MVM in closed loop
(docs/results/pcured_rg_loop.md: -0.043 at 15.7 cm, -0.063 at 9.7 cm, R-band sensing)
although its noisy open-loop error was within 2x of the MVM's (0.1 rad phases).

``python docs/results/pcured_rg_diagnosis.py OUTPUT_DIR [SAMPLES]`` writes
pcured_rg_diagnosis.{md,json,png} there. On the loop's own system (8 m, 16 x 16,
unmodulated 4-sided pyramid, both reconstructors calibrated on the instrument as in the
loop: the MVM full-frame at regularisation 0.03, row-global PCuReD w = 1 fitted with
photon-noise samples at 1e4):

1. Loop residuals: the tuning seed's (0) closed loops of each reconstructor at its tuned
   per-r0 gain (MVM 0.7 / 1.4, PCuReD 1.0 at 15.7 / 9.7 cm), 300 steps; the residual
   phase the truth sensor sees (fine grid, rad at 0.7 um) recorded every other step after
   the 100 settling steps; its mirror-fittable part ``c = fit(phi)`` in commands.
2. Per spatial frequency of the mirror's phase in the pupil (radial bins of its 2-D
   spectrum on the fine grid, cycles per actuator pitch), on the MVM loop's residuals:
   - the response ``g(f) = Re<R^(f) C*(f)> / <|C(f)|^2>`` of each reconstructor to the
     residuals at their amplitude, noise-free (the optical gain times the reconstructor's
     own small-signal gain), and to the same phases scaled to 5 % (small signal);
   - the error left after the best scalar gain per bin, noise-free, ``e(f)`` relative to
     ``<|C|^2>`` (what no loop gain can undo: the shape error);
   - the noise propagation ``<|R(noisy) - R(clean)|^2>`` per bin at 1e4 photons per pupil
     pixel, the loop's detector noise.
3. The residual spectra the two loops leave (each loop's own residuals).
4. The reference: the commands each reconstructs from the truth's flat frame.
5. The cheap fix tried: the row-global operators refitted (instrument push-pull, noise
   samples) on von Karman training phases at the loop residual's rms instead of 0.1 rad
   (``training_rms``), then its open-loop numbers as in 2, and closed loops (gain tuned
   on seed 0 over 0.7, 1.0, 1.4, grown past an edge once; seeds 1, 2; 300 steps).
"""

import json
import pathlib
import sys
import time

import numpy as np

from fwfs_rt.sim.e2e import R0S
from fwfs_rt.sim.loop import BANDS, LoopSystem, closed_loop

SENSING = BANDS["R"]
LOOP = dict(photons=1e4, read_noise=1.0, background=0.000321, steps=300, settle=100, sensing=SENSING,
            calibration="instrument")
GAINS = {"mvm": {0.157: 0.7, 0.097: 1.4}, "pcured-rg": {0.157: 1.0, 0.097: 1.0}}
MVM_REG = 0.03


class _Recorder:
    """Wraps the truth sensor's noisy ``frame``: keeps every other residual phase after settling."""

    def __init__(self, truth, settle):
        self.truth, self.settle, self.t, self.phases = truth, settle, 0, []
        self._frame = truth.frame

    def __call__(self, phase, **kw):
        if self.t >= self.settle and (self.t - self.settle) % 2 == 0:
            self.phases.append(np.array(phase, copy=True))
        self.t += 1
        return self._frame(phase, **kw)


def loop(system, rec, r0, seed, gain, record=False, **kw):
    atm = system.atmosphere(R0S[0], seed=seed).copy(r0)
    recorder = None
    if record:
        recorder = _Recorder(system.truth, LOOP["settle"])
        system.truth.frame = recorder
    try:
        res = closed_loop(system, rec, atmosphere=atm, seed=seed, gain=gain, regularisation=MVM_REG, **LOOP, **kw)
    finally:
        if record:
            del system.truth.frame       # back to the class's method
    return res.strehl, (recorder.phases if record else None)


def spectra_tools(system):
    """Spectra in the pupil, where the science sees the commands: the mirror's phase of a
    command vector on the fine grid (piston removed, zero outside the pupil), its 2-D
    transform binned radially in cycles per actuator pitch (edge actuators barely in the
    pupil, which a least-squares fit of a residual drives hard and no sensor sees, weigh
    what they do to the phase)."""
    on = system.on
    M, os_ = on.shape[0], system.telescope.os
    fy = np.fft.fftfreq(M)[:, None] * os_
    fx = np.fft.fftfreq(M)[None, :] * os_
    fr = np.sqrt(fx ** 2 + fy ** 2).ravel()
    edges = np.linspace(0, 0.5 * np.sqrt(2) + 1e-9, 9)
    bins = np.digitize(fr, edges) - 1

    def spec(c):
        ph = system.dm_fine.phase(np.asarray(c, np.float64))
        ph = np.where(on, ph - ph[on].mean(), 0.0)
        return np.fft.fft2(ph).ravel()

    def binned(v):
        return np.array([v[bins == b].sum() for b in range(len(edges) - 1)])
    centres = 0.5 * (edges[1:] + edges[:-1])
    return spec, binned, centres


def open_loop(system, recs, phases, photons_seed=7):
    spec, binned, centres = spectra_tools(system)
    truth = system.truth
    truth.set_noise(LOOP["photons"], LOOP["read_noise"], LOOP["background"], photons_seed)
    acc = {k: dict(cc=0, rc=0, rr=0, rc_s=0, cc_s=0, nn=0) for k in recs}
    C2 = 0
    for phi in phases:
        phi = np.where(system.on, phi - phi[system.on].mean(), 0.0)
        c = system.dm_fine.fit(phi)
        C = spec(c)
        C2 = C2 + binned(np.abs(C) ** 2)
        clean = truth.clean_frame(phi)
        small = truth.clean_frame(0.05 * phi)
        noisy = truth.frame(phi)
        for k, r in recs.items():
            R = spec(np.asarray(r.reconstruct(clean), np.float64))
            Rs = spec(np.asarray(r.reconstruct(small), np.float64) / 0.05)
            Rn = spec(np.asarray(r.reconstruct(noisy), np.float64))
            a = acc[k]
            a["rc"] = a["rc"] + binned(np.real(R * np.conj(C)))
            a["rr"] = a["rr"] + binned(np.abs(R) ** 2)
            a["rc_s"] = a["rc_s"] + binned(np.real(Rs * np.conj(C)))
            a["cc_s"] = a["cc_s"] + binned(np.abs(Rs) ** 2)
            a["nn"] = a["nn"] + binned(np.abs(Rn - R) ** 2)
    out = {"f": centres.tolist(), "C2": (C2 / len(phases)).tolist()}
    for k, a in acc.items():
        g = a["rc"] / C2
        gs = a["rc_s"] / C2
        # shape error after the best scalar gain per bin: <|R - g C|^2> / <|C|^2> ... over R's scale
        shape = (a["rr"] - a["rc"] ** 2 / C2) / C2 / np.maximum(g, 1e-12) ** 2
        shape_s = (a["cc_s"] - a["rc_s"] ** 2 / C2) / C2 / np.maximum(gs, 1e-12) ** 2
        noise = a["nn"] / C2 / np.maximum(g, 1e-12) ** 2
        # one number each, over all bins (C-weighted): the open-loop relative errors
        tot = dict(gain=float(a["rc"].sum() / C2.sum()),
                   gain_small=float(a["rc_s"].sum() / C2.sum()),
                   rel_error_clean=float(np.sqrt((a["rr"] - 2 * a["rc"] + C2).sum() / C2.sum())),
                   rel_noise=float(np.sqrt(a["nn"].sum() / C2.sum())))
        out[k] = dict(g=g.tolist(), g_small=gs.tolist(), shape=shape.tolist(), shape_small=shape_s.tolist(),
                      noise=noise.tolist(), total=tot)
    return out


def residual_spectrum(system, phases):
    spec, binned, centres = spectra_tools(system)
    P = 0
    for phi in phases:
        phi = np.where(system.on, phi - phi[system.on].mean(), 0.0)
        P = P + binned(np.abs(spec(system.dm_fine.fit(phi))) ** 2)
    on = system.on
    fit_err = np.mean([np.mean((phi - system.dm_fine.phase(system.dm_fine.fit(phi)))[on] ** 2) for phi in phases])
    tot = np.mean([np.mean((phi - phi[on].mean())[on] ** 2) for phi in phases])
    return dict(P=(P / len(phases)).tolist(), rms=float(np.sqrt(tot)), fit_rms=float(np.sqrt(fit_err)))


def main(out: str, samples: int = 100, closed_r0s=(0.157, 0.097)) -> None:
    d = pathlib.Path(out)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    system = LoopSystem()
    recs = {"mvm": system.linear("mvm", MVM_REG, 1e4, "instrument"),
            "pcured-rg": system.linear("pcured-rg", photons=1e4, calibration="instrument")}
    prev = d / "pcured_rg_diagnosis.json"
    prev_json = prev.read_text() if prev.exists() else None
    result = {"r0": {}}
    flat = system.instrument_frame(np.zeros(system.dm.actuators))
    result["reference"] = {k: float(np.sqrt(np.mean(np.asarray(r.reconstruct(flat), np.float64) ** 2)))
                           for k, r in recs.items()}
    for r0 in (0.157, 0.097):
        rr = result["r0"][str(r0)] = {}
        phases = {}
        for k in recs:
            cache = d / f"phases_{r0}_{k}.npz"      # the recorded residuals, kept for a re-analysis
            if cache.exists():
                z = np.load(cache)
                s, ph = float(z["strehl"]), list(z["phases"])
            else:
                s, ph = loop(system, k, r0, 0, GAINS[k][r0], record=True)
                np.savez(cache, strehl=s, phases=np.array(ph[:samples]))
            phases[k] = ph[:samples]
            rr[f"loop_{k}"] = dict(strehl=float(s), residual=residual_spectrum(system, phases[k]))
            print(f"{r0} {k}: tuning-seed loop Strehl {s:.3f}, residual rms {rr[f'loop_{k}']['residual']['rms']:.3f} "
                  f"rad at 0.7 um ({time.time() - t0:.0f} s)", flush=True)
        rr["open_loop"] = open_loop(system, recs, phases["mvm"])
        print(json.dumps({k: v["total"] for k, v in rr["open_loop"].items() if isinstance(v, dict)}), flush=True)
    (d / "pcured_rg_diagnosis.json").write_text(json.dumps(result, indent=1))

    # 5. the fix: operators fitted at the residual's amplitude
    res_rms = np.mean([result["r0"][k]["loop_mvm"]["residual"]["rms"] for k in result["r0"]])
    from fwfs_rt import PCuReD

    t1 = time.time()
    refit = PCuReD(system.model, system.dm, preprocessing="row-global", photons=1e4,
                   measure=system.instrument_frame, training_rms=float(res_rms))
    result["refit"] = dict(training_rms=float(res_rms), seconds=time.time() - t1)
    print(f"refit at {res_rms:.3f} rad: {time.time() - t1:.0f} s", flush=True)
    for r0 in (0.157, 0.097):
        atm_phases = list(np.load(d / f"phases_{r0}_mvm.npz")["phases"])
        result["r0"][str(r0)]["open_loop_refit"] = open_loop(system, {"pcured-rg refit": refit}, atm_phases[:samples])
        print(r0, json.dumps(result["r0"][str(r0)]["open_loop_refit"]["pcured-rg refit"]["total"]), flush=True)
    (d / "pcured_rg_diagnosis.json").write_text(json.dumps(result, indent=1))
    # the closed loops of an earlier run with the same refit (the same operators: the fit
    # is seeded) are kept: a re-analysis of the open-loop numbers does not rerun them
    earlier = json.loads(prev_json) if prev_json else {}
    if abs(earlier.get("refit", {}).get("training_rms", -1.0) - res_rms) < 1e-9 and earlier.get("closed_refit"):
        result["closed_refit"] = earlier["closed_refit"]
        result["closed_refit_reused"] = sorted(earlier["closed_refit"])
    closed = result.setdefault("closed_refit", {})
    for r0 in closed_r0s:
        if str(r0) in closed:
            continue
        grid = [0.7, 1.0, 1.4]
        tune = {g: loop(system, refit, r0, 0, g)[0] for g in grid}
        for _ in range(1):
            best = max(tune, key=tune.get)
            if best == grid[0]:
                g = round(grid[0] / 1.4, 3)
            elif best == grid[-1]:
                g = round(grid[-1] * 1.4, 3)
            else:
                break
            grid = sorted(grid + [g])
            tune[g] = loop(system, refit, r0, 0, g)[0]
        best = max(tune, key=tune.get)
        table = {seed: loop(system, refit, r0, seed, best)[0] for seed in (1, 2)}
        closed[str(r0)] = dict(tuning={str(g): float(v) for g, v in tune.items()}, gain=best,
                               edge=best in (min(grid), max(grid)), seeds={str(k): float(v) for k, v in table.items()})
        print(r0, json.dumps(closed[str(r0)]), f"({time.time() - t0:.0f} s)", flush=True)
        (d / "pcured_rg_diagnosis.json").write_text(json.dumps(result, indent=1))
    result["seconds"] = time.time() - t0
    (d / "pcured_rg_diagnosis.json").write_text(json.dumps(result, indent=1))




def figure(out: str) -> None:
    """pcured_rg_diagnosis.png from the json in OUTPUT_DIR (``... --figure OUTPUT_DIR``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = pathlib.Path(out)
    res = json.loads((d / "pcured_rg_diagnosis.json").read_text())
    fig, ax = plt.subplots(2, 3, figsize=(13, 7), constrained_layout=True)
    for i, (r0, rr) in enumerate(sorted(res["r0"].items(), reverse=True)):
        ol = rr["open_loop"]
        f = np.array(ol["f"])
        extra = rr.get("open_loop_refit", {})
        for name, v, style in [("mvm", ol["mvm"], "-"), ("pcured-rg", ol["pcured-rg"], "--")] + \
                [(k, v, ":") for k, v in extra.items() if isinstance(v, dict)]:
            ax[i, 0].plot(f, v["g"], style, marker="o", label=f"{name}, loop amplitude")
            ax[i, 0].plot(f, v["g_small"], style, marker="x", label=f"{name}, 5 % amplitude")
            ax[i, 1].semilogy(f, v["shape"], style, marker="o", label=f"{name}: shape error")
            ax[i, 1].semilogy(f, v["noise"], style, marker="x", label=f"{name}: noise")
            if "shape_small" in v:
                ax[i, 1].semilogy(f, v["shape_small"], style, marker="^", label=f"{name}: shape error, 5 %")
        for k, style in (("mvm", "-"), ("pcured-rg", "--")):
            ax[i, 2].semilogy(f, rr[f"loop_{k}"]["residual"]["P"], style, marker="o",
                              label=f"{k} loop (Strehl {rr[f'loop_{k}']['strehl']:.3f})")
        ax[i, 0].set_ylabel(f"r0 = {float(r0) * 100:.1f} cm\nresponse g(f)")
        ax[i, 1].set_ylabel("per bin / <|C|^2>, gain-corrected")
        ax[i, 2].set_ylabel("each loop's residual power\n(mirror-fittable part, in the pupil)")
        for a in ax[i]:
            a.set_xlabel("spatial frequency [cycles / actuator pitch]")
            a.legend(fontsize=6)
    fig.savefig(d / "pcured_rg_diagnosis.png", dpi=110)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--figure":
        figure(sys.argv[2])
    elif len(sys.argv) in (2, 3, 4):
        # a 4th argument: the r0 values [m] of the refit's closed loops, comma-separated
        main(sys.argv[1], *(int(a) for a in sys.argv[2:3]),
             *([tuple(float(v) for v in sys.argv[3].split(","))] if len(sys.argv) == 4 else []))
        figure(sys.argv[1])
    else:
        sys.exit("usage: python docs/results/pcured_rg_diagnosis.py OUTPUT_DIR [SAMPLES [R0S]] | --figure OUTPUT_DIR")
