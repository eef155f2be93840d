"""The other side of rtc_loop: a closed-loop simulator that feeds it frames through shared
memory, applies the commands it returns and checks them.

    python examples/rtc/producer.py PATH/TO/rtc_loop [--frames 300] [--slots 8] [--rtc-args "--cpu 1"]

1. Builds a small adaptive-optics system with the simulator (fwfs_rt.sim.loop.LoopSystem:
   a 4 m telescope, 8 x 8 subapertures, truth oversampling 4, the unmodulated pyramid
   on a 16 x 16 detector, a 9 x 9 Fried mirror) and a float32 fwfs_rt.Pipeline on its
   model (MVM seed, 3 NOPE iterations, gain 0.3), saved as a FITS calibration.
2. Creates the frames ring (shm_ring.h's layout, mirrored by RingLayout below), starts
   rtc_loop on it, and waits for rtc_loop's commands ring to appear.
3. Closes the loop: frame t is the truth sensor (photon and read noise) seeing a
   frozen-flow atmosphere (one layer, r0 = 15 cm at 500 nm, 10 m/s, K band) minus the
   mirror, which applies the commands rtc_loop returned for frame t - 2 (the simulator's
   2-frame delay at 1 kHz; frames are produced as fast as the loop allows). A few frames
   get NaN pixels: rtc_loop must refuse them (non_finite_frame) and hold its commands.
4. Sets the stop flag, waits for rtc_loop to exit, removes the frames ring, and checks
   every frame's commands and status against the same pipeline run in-process
   (fwfs_rt.Pipeline.load of the saved file, float32) on the same frames.

Tolerance: rtc_loop's library and this process's extension are two builds of the same
float32 code, which differ only where the compilers or FFTW order operations
differently; that moves a command by a few hundred float32 roundings (2^-24 each) of the
largest terms at worst, ~1e-6 of the largest command in practice, so commands must agree
to 1e-5 of the frame's largest command, and a refused frame's commands must equal the
previous frame's bit for bit. Exits 0 when every frame agrees, 1 on any mismatch, 2 on
a set-up failure; prints one summary line.

Shared memory: /dev/shm files opened with os.open and mapped with mmap (Linux). Python
has no atomics: the seqlock writes below are plain aligned 8-byte stores, which x86-64
makes visible to other cores in program order (total store order), and the reads are
ordered the same way; on another CPU architecture the script refuses to run.
"""

from __future__ import annotations

import argparse
import mmap
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import fwfs_rt
from fwfs_rt.metrics import piston_free
from fwfs_rt.sim.atmosphere import Layer
from fwfs_rt.sim.loop import LoopSystem, Telescope

REL_TOLERANCE = 1e-5
SENSING = 2.2e-6          # sensing wavelength [m] (K band)
STATUSES = fwfs_rt.pipeline.STATUSES


class RingLayout:
    """shm_ring.h's layout [bytes]; both must change together."""

    MAGIC = 0x474E495253465746          # "FWFSRING" in little-endian bytes
    VERSION = 1
    HEADER_BYTES = 256
    SLOT_HEADER_BYTES = 64
    ELEMENT_SIZE = 4
    # header fields: (offset, dtype)
    magic, version, header_bytes, slots, values, element_size, slot_bytes = (
        (0, "<u8"), (8, "<u4"), (12, "<u4"), (16, "<u4"), (20, "<u4"), (24, "<u4"), (28, "<u4"))
    published, stop = (64, "<u8"), (128, "<u4")
    # slot fields, from the slot's start
    seq, id, timestamp_ns, status = (0, "<u8"), (8, "<u8"), (16, "<u8"), (24, "<i4")

    @classmethod
    def slot_bytes_for(cls, values: int) -> int:
        return (cls.SLOT_HEADER_BYTES + values * cls.ELEMENT_SIZE + 63) // 64 * 64


class Ring:
    """A ring mapped from /dev/shm/NAME: created here (the frames ring: this process
    writes) or attached (the commands ring: this process reads)."""

    def __init__(self, name: str, mm: mmap.mmap, created: bool):
        self.name, self.mm, self.created = name, mm, created
        L = RingLayout
        self.slots = int(self._field(L.slots)[0])
        self.values = int(self._field(L.values)[0])
        self.slot_bytes = int(self._field(L.slot_bytes)[0])
        self._published = self._field(L.published)
        self._stop = self._field(L.stop)
        self._seq, self._id, self._stamp, self._status, self._data = [], [], [], [], []
        for k in range(self.slots):
            base = L.HEADER_BYTES + k * self.slot_bytes
            self._seq.append(self._field(L.seq, base))
            self._id.append(self._field(L.id, base))
            self._stamp.append(self._field(L.timestamp_ns, base))
            self._status.append(self._field(L.status, base))
            self._data.append(np.frombuffer(mm, np.float32, self.values, base + L.SLOT_HEADER_BYTES))

    def _field(self, field, base=0):
        offset, dtype = field
        return np.frombuffer(self.mm, dtype, 1, base + offset)

    @classmethod
    def create(cls, name: str, slots: int, values: int) -> "Ring":
        L = RingLayout
        path = Path("/dev/shm") / name
        size = L.HEADER_BYTES + slots * L.slot_bytes_for(values)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        for field, value in ((L.version, L.VERSION), (L.header_bytes, L.HEADER_BYTES), (L.slots, slots),
                             (L.values, values), (L.element_size, L.ELEMENT_SIZE),
                             (L.slot_bytes, L.slot_bytes_for(values))):
            np.frombuffer(mm, field[1], 1, field[0])[0] = value
        np.frombuffer(mm, L.magic[1], 1, L.magic[0])[0] = L.MAGIC     # last: the header is complete
        return cls(name, mm, True)

    @classmethod
    def attach(cls, name: str, values: int, timeout: float, alive) -> "Ring":
        """Waits (up to `timeout` [s], while alive() is true) for ring NAME to exist with
        a complete header of `values` float32 values per slot."""
        L = RingLayout
        path = Path("/dev/shm") / name
        deadline = time.monotonic() + timeout
        while True:
            if path.exists() and path.stat().st_size >= L.HEADER_BYTES:
                fd = os.open(path, os.O_RDONLY)
                try:
                    mm = mmap.mmap(fd, 0, mmap.MAP_SHARED, mmap.PROT_READ)
                finally:
                    os.close(fd)
                if int(np.frombuffer(mm, L.magic[1], 1, L.magic[0])[0]) == L.MAGIC:
                    ring = cls(name, mm, False)
                    got = (int(np.frombuffer(mm, L.version[1], 1, L.version[0])[0]), ring.values)
                    if got != (L.VERSION, values):
                        raise RuntimeError(f"{path}: expected version {L.VERSION} with {values} values per "
                                           f"slot, got version {got[0]} with {got[1]}")
                    return ring
                mm.close()
            if not alive():
                raise RuntimeError(f"{path}: rtc_loop exited before creating it")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{path}: not created within {timeout:.0f} s")
            time.sleep(1e-3)

    # ---- the writer ---------------------------------------------------------------------
    def write(self, data: np.ndarray, frame_id: int) -> None:
        """Publishes the next record: seq odd, the fields and data, seq even, then the
        counter (each an aligned store, seen in this order on x86-64)."""
        n = int(self._published[0])
        k = n % self.slots
        seq = int(self._seq[k][0])
        self._seq[k][0] = seq + 1
        self._id[k][0] = frame_id
        self._stamp[k][0] = time.monotonic_ns()       # CLOCK_MONOTONIC, as rtc_loop's clock
        self._status[k][0] = 0
        self._data[k][:] = data.ravel()
        self._seq[k][0] = seq + 2
        self._published[0] = n + 1

    def set_stop(self) -> None:
        self._stop[0] = 1

    # ---- the reader ---------------------------------------------------------------------
    def published(self) -> int:
        return int(self._published[0])

    def stopped(self) -> bool:
        return bool(self._stop[0])

    def read(self, n: int):
        """Record n (published > n) as (id, status, data copy), or None when the writer
        overwrote it: the seqlock check of shm_ring.h."""
        k, want = n % self.slots, 2 * (n // self.slots + 1)
        if int(self._seq[k][0]) != want:
            return None
        frame_id, status, data = int(self._id[k][0]), int(self._status[k][0]), self._data[k].copy()
        if int(self._seq[k][0]) != want:
            return None
        return frame_id, status, data

    def close(self) -> None:
        del self._published, self._stop, self._seq, self._id, self._stamp, self._status, self._data
        self.mm.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rtc_loop", help="path of the rtc_loop executable")
    ap.add_argument("--frames", type=int, default=300, help="frames to run (default 300)")
    ap.add_argument("--slots", type=int, default=8, help="ring slots (default 8)")
    ap.add_argument("--bad", type=int, nargs="*", default=None,
                    help="frames given NaN pixels (default: 3 frames spread over the run)")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for rtc_loop at each step")
    ap.add_argument("--rtc-args", default="", help="more options for rtc_loop, e.g. \"--cpu 1 --mlock\"")
    ap.add_argument("--workdir", default=None, help="where the calibration file goes (default: a temporary "
                    "directory, removed at the end)")
    args = ap.parse_args(argv)
    if platform.machine() not in ("x86_64", "AMD64"):
        print(f"producer: the Python seqlock relies on x86-64's store order; this machine is "
              f"{platform.machine()}", file=sys.stderr)
        return 2
    if not sys.platform.startswith("linux") or not Path("/dev/shm").is_dir():
        print("producer: needs Linux POSIX shared memory (/dev/shm)", file=sys.stderr)
        return 2
    if args.frames < 10 or args.slots < 4:
        print(f"producer: --frames: expected >= 10, --slots: expected >= 4 (2 frames are in flight); got "
              f"{args.frames} and {args.slots}", file=sys.stderr)
        return 2
    K = args.frames
    bad = sorted(set(args.bad if args.bad is not None else (K // 5, K // 5 + 1, 2 * K // 3)))
    if any(not 2 <= b < K for b in bad):
        print(f"producer: --bad: expected frame numbers in [2, {K}), got {bad}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="fwfs_rtc_") as tmp:
        return run(args, K, bad, Path(args.workdir or tmp))


def run(args, K: int, bad: list, workdir: Path) -> int:
    # ---- the system, the pipeline, its calibration file ----
    system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))
    pipe = fwfs_rt.Pipeline(system.model, system.dm, seed="mvm", iterations=3, gain=0.3, dtype="float32",
                            telemetry=16)
    workdir.mkdir(parents=True, exist_ok=True)
    cal = workdir / "rtc_calibration.fits"
    pipe.save(cal, overwrite=True)
    N, na = system.model.N, system.dm.actuators
    atmosphere = system.atmosphere(0.15, layers=[Layer(1.0, 10.0, 30.0)], seed=7)
    system.truth.set_noise(1e4, 1.0, 0.000321, np.random.SeedSequence(8))
    on, to_path = system.on, SENSING / (2 * np.pi)

    tag = f"fwfs_rtc_{os.getpid()}"
    frames_name, commands_name = f"{tag}_frames", f"{tag}_commands"
    try:
        frames = Ring.create(frames_name, args.slots, N * N)
    except FileExistsError:
        print(f"producer: /dev/shm/{frames_name} exists (a previous run's?): remove it", file=sys.stderr)
        return 2
    commands = proc = None
    alive = lambda: proc.poll() is None   # noqa: E731
    sent, got = [], {}                    # frames as sent; frame id -> (status, commands)
    rms_open, rms_closed = [], []
    out = err = ""
    try:
        try:
            proc = subprocess.Popen([args.rtc_loop, str(cal), frames_name, commands_name,
                                     *shlex.split(args.rtc_args)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except OSError as e:
            print(f"producer: rtc_loop: cannot start {args.rtc_loop}: {e}", file=sys.stderr)
            return 2
        commands = Ring.attach(commands_name, na, args.timeout, alive)

        def commands_of(t: int):
            """rtc_loop's record for frame t (record n = frame n: the loop misses none)."""
            deadline = time.monotonic() + args.timeout
            while commands.published() <= t:
                if not alive():
                    raise RuntimeError(f"rtc_loop exited before publishing the commands of frame {t}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no commands for frame {t} within {args.timeout:.0f} s")
                time.sleep(0)
            rec = commands.read(t)
            if rec is None:
                raise RuntimeError(f"commands of frame {t} overwritten before they were read")
            frame_id, status, data = rec
            if frame_id != t:
                raise RuntimeError(f"commands record {t} carries frame id {frame_id}")
            return status, data

        for t in range(K):
            applied = np.zeros(na) if t < 2 else got[t - 2][1].astype(np.float64)
            atmosphere.step()
            opd = atmosphere.phase(500e-9) * (500e-9 / (2 * np.pi))            # [m]
            residual = (opd - system.dm_fine.phase(applied) * to_path) * (2 * np.pi / SENSING)   # [rad]
            rms_open.append(float(np.sqrt(np.mean(piston_free(opd * (2 * np.pi / SENSING), on) ** 2))))
            rms_closed.append(float(np.sqrt(np.mean(piston_free(residual, on) ** 2))))
            frame = system.truth.frame(residual).astype(np.float32)
            if t in bad:
                frame[N // 2, N // 4] = np.nan                                  # a pupil-image pixel
            sent.append(frame)
            frames.write(frame, t)
            if t >= 1:
                got[t - 1] = commands_of(t - 1)
        got[K - 1] = commands_of(K - 1)
        frames.set_stop()
        out, err = proc.communicate(timeout=args.timeout)
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        frames.set_stop()
        try:
            o, r = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            o, r = proc.communicate()
        print(f"producer: {e}\nrtc_loop stdout:\n{o}\nrtc_loop stderr:\n{r}", file=sys.stderr)
        return 1
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        frames.close()
        if commands is not None:
            commands.close()
        for name in (frames_name, commands_name):      # rtc_loop removes its own; a crash may not
            Path("/dev/shm", name).unlink(missing_ok=True)

    for line in err.splitlines():          # rtc_loop's warnings (--cpu, --mlock, FFT plans)
        print(f"producer: {line}", file=sys.stderr)

    # ---- the check: the same pipeline in-process on the same frames ----
    problems = []
    if proc.returncode != 0:
        problems.append(f"rtc_loop exited with {proc.returncode}: {err.strip()}")
    summary = [line for line in out.splitlines() if line.startswith("rtc_loop: frames=")]
    fields = dict(kv.split("=") for kv in summary[-1].split()[1:]) if summary else {}
    if fields.get("frames") != str(K) or fields.get("missed") != "0":
        problems.append(f"rtc_loop's summary: expected frames={K} missed=0, got {summary or out!r}")
    if fields.get("non_finite_frame") != str(len(bad)):
        problems.append(f"rtc_loop's summary: expected non_finite_frame={len(bad)}, got {summary}")
    ref = fwfs_rt.Pipeline.load(cal)
    worst = 0.0
    for t in range(K):
        r = ref.process(sent[t])
        status, c = got[t]
        name = STATUSES[status] if 0 <= status < len(STATUSES) else f"code {status}"
        if name != r.status:
            problems.append(f"frame {t}: rtc_loop's status {name}, in-process {r.status}")
        if (t in bad) != (name == "non_finite_frame"):
            problems.append(f"frame {t}: status {name}, expected "
                            f"{'non_finite_frame' if t in bad else 'ok or seed_only'}")
        if t in bad and t > 0 and not np.array_equal(c, got[t - 1][1]):
            problems.append(f"frame {t}: refused, but the commands changed from frame {t - 1}'s")
        largest = float(np.max(np.abs(r.commands)))
        err_t = float(np.max(np.abs(c.astype(np.float64) - r.commands)))
        if not np.isfinite(err_t) or err_t > REL_TOLERANCE * largest:
            problems.append(f"frame {t}: commands differ by {err_t:.3g} > {REL_TOLERANCE:g} x {largest:.4g}")
        if largest > 0:
            worst = max(worst, err_t / largest)
    half = K // 2
    open_rms, closed_rms = float(np.mean(rms_open[half:])), float(np.mean(rms_closed[half:]))
    if not closed_rms < 0.5 * open_rms:       # the loop closes only when the commands are applied right
        problems.append(f"the loop did not close: residual {closed_rms:.3f} rad rms against "
                        f"{open_rms:.3f} rad open loop")
    for p in problems[:20]:
        print(f"producer: MISMATCH {p}", file=sys.stderr)
    print(f"producer: {K} frames through rtc_loop ({len(bad)} with NaN pixels), worst "
          f"|rtc_loop - in-process| {worst:.2e} of the largest command (tolerance {REL_TOLERANCE:g}), "
          f"residual {closed_rms:.3f} rad rms closed loop vs {open_rms:.3f} open loop (K band, last "
          f"{K - half} frames); {len(problems)} mismatches | {summary[-1] if summary else 'no rtc_loop summary'}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
