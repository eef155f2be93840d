"""Pipeline telemetry on disk: a recorder thread that drains a pipeline's telemetry ring
into a file while the loop runs (the loop never waits for it: when the recorder falls
behind, the ring drops records and counts them), and the reader and summary behind
``fwfs-rt telemetry FILE``.

File format (``.fwtel``): the line ``FWFSTEL1``, one line of JSON describing the
recording (actuators, frame size, whether frames are recorded, the stage and status
names, the dtype), then fixed-size little-endian records, one per frame::

    frame u8 | status i4 | nope_iterations i4 | residual_first f8 | residual_last f8 |
    ns i8[stages] | commands <dtype>[actuators] | (frame <dtype>[N*N], when recorded)

and, when the recording is closed, a last JSON line after ``FWFSEND`` with the count of
records the ring dropped. Records are appended as they are drained, so a recording that
was cut short can still be read up to its last whole record.
"""

from __future__ import annotations

import json
import pathlib
import threading

import numpy as np

__all__ = ["TelemetryRecorder", "read_telemetry", "summary", "MAGIC"]

MAGIC = b"FWFSTEL1\n"
END = b"FWFSEND"


def _record_dtype(header: dict) -> np.dtype:
    fields = [("frame", "<u8"), ("status", "<i4"), ("nope_iterations", "<i4"), ("residual_first", "<f8"),
              ("residual_last", "<f8"), ("ns", "<i8", (len(header["stages"]),)),
              ("commands", header["dtype"], (header["actuators"],))]
    if header["frames"]:
        fields.append(("frames", header["dtype"], (header["n"], header["n"])))
    return np.dtype(fields)


class TelemetryRecorder:
    """Drains `pipeline`'s telemetry into `path` every `period` [s] on its own thread.

    Use as a context manager (``with TelemetryRecorder(pipe, "run.fwtel"): ...``) or call
    :meth:`start` and :meth:`stop`; :meth:`stop` drains what is left and closes the file.
    """

    def __init__(self, pipeline, path, period: float = 0.02):
        from .pipeline import STAGES, STATUSES

        self.pipeline, self.path, self.period = pipeline, pathlib.Path(path), float(period)
        t = pipeline.calibration["options"]
        self.header = dict(actuators=pipeline.actuators, n=pipeline.N, frames=bool(t["telemetry_frames"]),
                           stages=list(STAGES), statuses=list(STATUSES), dtype=np.dtype(pipeline.dtype).str,
                           seed=pipeline.calibration["seed"], iterations=pipeline.iterations)
        self._dtype = _record_dtype(self.header)
        self._stop = threading.Event()
        self._thread = None
        self._file = None
        self.records = 0

    def start(self) -> "TelemetryRecorder":
        self._file = open(self.path, "wb")
        self._file.write(MAGIC + json.dumps(self.header).encode() + b"\n")
        self._thread = threading.Thread(target=self._run, name="fwfs-telemetry", daemon=True)
        self._thread.start()
        return self

    def _drain(self) -> None:
        t = self.pipeline.drain_telemetry()
        k = len(t["frame"])
        if not k:
            return
        rec = np.empty(k, self._dtype)
        for name in ("frame", "status", "nope_iterations", "residual_first", "residual_last", "ns", "commands"):
            rec[name] = t[name]
        if self.header["frames"]:
            rec["frames"] = t["frames"]
        self._file.write(rec.tobytes())
        self.records += k

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._drain()

    def stop(self) -> int:
        """Stop the thread, drain the rest, close the file; returns the records written."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._drain()
        self._file.write(END + json.dumps({"dropped": int(self.pipeline.drain_telemetry(0)["dropped"]),
                                           "records": self.records}).encode() + b"\n")
        self._file.close()
        return self.records

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def read_telemetry(path) -> dict:
    """A recording as arrays (the record fields), plus ``header`` and ``dropped``
    (None when the recording was not closed). ValueError naming the file when it is not
    a telemetry recording."""
    path = pathlib.Path(path)
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"path: {str(path)!r} is not an fwfs_rt telemetry recording (no {MAGIC[:-1].decode()} line)")
    line_end = data.index(b"\n", len(MAGIC))
    try:
        header = json.loads(data[len(MAGIC):line_end])
        dtype = _record_dtype(header)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"path: {str(path)!r} has an unreadable header: {e}") from None
    body = data[line_end + 1:]
    dropped = None
    end = body.rfind(END)
    if end >= 0 and (end % dtype.itemsize == 0):
        try:
            dropped = int(json.loads(body[end + len(END):])["dropped"])
            body = body[:end]
        except (ValueError, KeyError):
            dropped = None
    whole = len(body) // dtype.itemsize
    rec = np.frombuffer(body[:whole * dtype.itemsize], dtype)
    out = {name: rec[name].copy() for name in dtype.names}
    out.update(header=header, dropped=dropped)
    return out


def summary(tel: dict) -> dict:
    """Frames, dropped records, statuses, per-stage latency percentiles [us], NOPE's
    iterations and residual norms, the commands' rms: the figures ``fwfs-rt telemetry``
    prints."""
    h = tel["header"]
    ns = tel["ns"].astype(np.float64) / 1e3
    stats = {}
    for j, stage in enumerate(h["stages"]):
        v = ns[:, j] if len(ns) else np.zeros(1)
        stats[stage] = {q: float(np.percentile(v, p)) for q, p in (("p50", 50), ("p90", 90), ("p99", 99))}
        stats[stage]["max"] = float(v.max())
    codes, counts = np.unique(tel["status"], return_counts=True)
    frames = tel["frame"]
    gaps = int(np.sum(np.diff(frames.astype(np.int64)) - 1)) if len(frames) > 1 else 0
    return {"records": int(len(frames)), "dropped": tel["dropped"], "missing frames": gaps,
            "statuses": {h["statuses"][int(c)]: int(k) for c, k in zip(codes, counts)},
            "microseconds": stats,
            "nope_iterations_mean": float(np.mean(tel["nope_iterations"])) if len(frames) else 0.0,
            "residual_last_median": float(np.median(tel["residual_last"])) if len(frames) else 0.0,
            "commands_rms_median": float(np.median(np.sqrt(np.mean(tel["commands"].astype(np.float64) ** 2,
                                                                  axis=1)))) if len(frames) else 0.0}
