"""Replays a 2x-model result script with a fake loop executor: every loop the script asks
for is answered by its stored run (looked up by task in the committed e2e_model2x_*.json),
and the outputs it writes are compared with the committed files (.csv, .md and .png byte
for byte, .json less its wall times). A check that a change to the scripts' shared code
(e2e_model2x_stages.py) leaves every stored table as it was, without running a loop:

    python docs/results/e2e_model2x_replay.py R139 K139 R120 K97 Kdet

exits 1 if any output differs (Kdet: docs/results/e2e_detector_K.py, the detector-model
rows next to the stored MVM rows of e2e_model2x_K97.json). (A loop stored twice -- a rerun check, a tuned and a per-r0
row of one loop -- is answered by the copy of the task's name and per-r0 flag, the latest
first: their Strehls agree bit for bit except fine2's 15.7 cm check in R139, 2e-4 after
rounding-level C++ changes, where the rerun is the one the script made.)
"""

import filecmp
import json
import pathlib
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from e2e_model2x import ROW                      # noqa: E402
from e2e_model2x_stages import RESULT_KEYS       # noqa: E402


def _kind(name):
    name = name.replace(" (per-r0 gain)", "")
    return "mvm+nope" if name == ROW else name


class StoredLoops:
    """An executor answering each task with its stored run (a KeyError if none)."""

    def __init__(self, runs):
        self.runs, self.tasks = list(reversed(runs)), []

    def map(self, tasks, progress, label):
        out = []
        for t in tasks:
            self.tasks.append(t)
            want = {k: v for k, v in t.items() if k not in ("name", "reconstructor", "per_r0")}
            hits = [r for r in self.runs if _kind(r["reconstructor"]) == t["reconstructor"]
                    and all(k in r and r[k] == v for k, v in want.items())]
            if not hits:
                raise KeyError(f"no stored run of {t!r}")
            hits.sort(key=lambda r: (bool(r.get("per_r0")) != bool(t.get("per_r0")),
                                     r["reconstructor"] != t.get("name")))
            out.append(dict(t, **{k: hits[0][k] for k in RESULT_KEYS}))
        return out

    def close(self):
        pass


def _compare(out, stem):
    same = True
    for ext, name in (("csv", "e2e.csv"), ("md", "e2e_table.md"), ("png", "e2e.png")):
        ok = filecmp.cmp(out / name, HERE / f"{stem}.{ext}", shallow=False)
        print(f"{stem}.{ext}: {'identical' if ok else 'DIFFERS'}")
        same &= ok
    a, b = (json.loads(p.read_text()) for p in (out / "e2e.json", HERE / f"{stem}.json"))
    a.pop("seconds")
    b.pop("seconds")
    print(f"{stem}.json (less seconds): {'identical' if a == b else 'DIFFERS'}")
    return same and a == b


#: The scripts outside the e2e_model2x_* names: which -> the stem of the script and its outputs.
STEMS = {"Kdet": "e2e_detector_K"}


def replay(which: str) -> bool:
    stem = STEMS.get(which, f"e2e_model2x_{which}")
    d = json.loads((HERE / f"{stem}.json").read_text())
    loops = StoredLoops(d["runs"] + d["tuning_runs"])
    out = pathlib.Path(tempfile.mkdtemp(prefix=f"replay_{which}_"))
    if which in ("R139", "K139"):     # these scripts build their executor: replace it
        import e2e_model2x_139
        import e2e_model2x_K139

        mod = e2e_model2x_139 if which == "R139" else e2e_model2x_K139
        mod._Loops, mod.Sweep = (lambda *a, **k: loops), (lambda *a, **k: None)
        mod.main(str(out))
        if which == "R139":
            mod.grow(str(out))
    elif which in ("R120", "K97", "Kdet"):
        import importlib

        importlib.import_module(stem).main(str(out), executor=loops)
    else:
        raise ValueError(f"which: expected R139, K139, R120, K97 or Kdet, got {which!r}")
    print(f"{which}: {len(loops.tasks)} loops asked, stored 'loops run' {d['seconds'].get('loops run')}")
    return _compare(out, stem)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: python docs/results/e2e_model2x_replay.py R139|K139|R120|K97|Kdet ...")
    results = [replay(w) for w in sys.argv[1:]]
    sys.exit(0 if all(results) else 1)
