"""Seed corpora and the calibration of the libFuzzer targets in tests/fuzz (run by
tests/test_fuzz.py and bench/fuzz.py; importable or `python make_corpus.py DIR`).

Everything is written by the Python side (`fwfs_rt.Pipeline(...).save`), on an 8 x 8
pyramid (D = 4) so that a whole calibration file is 30-60 kB and one load takes well
under a millisecond of the fuzzer's time.

- `load/`: inputs of fuzz_calibration: one mode byte (bit 0 set: the target recomputes
  every HDU's checksums before loading, so that mutations reach past the checksum test
  into the keywords and arrays) then the file's bytes; valid files of every seed kind and
  option HDU, and truncations of them (at every HDU boundary and inside the data).
- `process/`: inputs of fuzz_process: frames (float32 N*N, raw detector values) for
  `process.fits`: model frames of random mirror shapes plus background, a NaN on a good
  and on a bad pixel, saturated, zero, negative and huge frames.
- `load/regress_*`: the inputs that crashed fuzz_calibration before the fixes (the CI run
  executes every seed first, so these stay fixed).
"""

import sys
from pathlib import Path

import numpy as np

N, D, OFFSET = 8, 4, 2


def _system():
    import fwfs_rt

    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, OFFSET), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    return fwfs_rt, sensor, dm


def _hdu_ends(data: bytes):
    """Byte offsets where each HDU ends (FITS: headers end with an END card, 2880-byte
    records), read with astropy when it is there (the `fits` extra)."""
    try:
        from astropy.io import fits
        import io

        with fits.open(io.BytesIO(data)) as h:
            return [hdu.fileinfo()["datLoc"] + hdu.fileinfo()["datSpan"] for hdu in h]
    except ImportError:
        return list(range(2880, len(data) + 1, 2880 * 4))


def _regressions(data: bytes):
    """Inputs that crashed fuzz_calibration before the loader and the C API were fixed
    (each a valid file with one value changed and its checksums recomputed, mode 0): name
    -> bytes. Without astropy (the `fits` extra) none."""
    try:
        from astropy.io import fits
        import io
    except ImportError:
        return {}

    def edited(edit):
        with fits.open(io.BytesIO(data)) as h:
            edit(h)
            out = io.BytesIO()
            h.writeto(out, checksum=True)
        return bytes([0]) + out.getvalue()

    def nan_pupil(h):
        p = h["PUPIL"].data.copy()
        p[N // 2, N // 2] = np.nan
        h["PUPIL"].data = p

    def no_mirror_regularisation(h):
        h[0].header["MIRREG"] = 0.0

    def huge_telemetry(h):
        h[0].header["TELEMTRY"] = 2**31 - 1

    # a NaN pupil pixel passed the loader; the pipeline refused it without naming the file.
    # MIRREG = 0: the mirror fit's normal matrix cannot be factorised, refused by the
    # pipeline without naming the file. TELEMTRY = 2^31 - 1: a telemetry ring of hundreds of GB.
    return {"regress_nan_pupil": edited(nan_pupil), "regress_mirreg_zero": edited(no_mirror_regularisation),
            "regress_telemetry_huge": edited(huge_telemetry)}


def write(directory) -> Path:
    """Writes directory/load/, directory/process/ and directory/process.fits; returns
    the directory."""
    fwfs_rt, sensor, dm = _system()
    d = Path(directory)
    (d / "load").mkdir(parents=True, exist_ok=True)
    (d / "process").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    bad = np.zeros((N, N), bool)
    bad[0, 1] = bad[N // 2, N // 2 - 1] = True
    background = np.full((N, N), 2.0)
    flat = 1 + 0.05 * rng.random((N, N))
    variants = {
        "mvm": dict(seed="mvm", iterations=2),
        "mvm_slopes": dict(seed="mvm-slopes", iterations=1, background=background, flat=flat, bad_pixels=bad),
        "pcured": dict(seed="pcured", iterations=1, telemetry=4, telemetry_frames=True),
        "mvm_slopes_lock": dict(seed="mvm-slopes", iterations=0, saturation=1e4, max_saturated=0.1,
                                lock_factor=3.0, clip=1.0, leak=0.01, dtype="float64"),
    }
    for name, kw in variants.items():
        path = d / f"{name}.fits"
        kw.setdefault("telemetry", 8)
        fwfs_rt.Pipeline(sensor, dm, **kw).save(path, overwrite=True)
        data = path.read_bytes()
        path.unlink()
        for mode in (0, 1):
            (d / "load" / f"{name}_{mode}").write_bytes(bytes([mode]) + data)
        for k, end in enumerate(_hdu_ends(data)[:-1]):
            (d / "load" / f"{name}_cut{k}_1").write_bytes(bytes([1]) + data[:end])
        (d / "load" / f"{name}_cut_mid_0").write_bytes(bytes([0]) + data[: len(data) // 2 + 17])
        if name == "mvm_slopes_lock":
            for regression, content in _regressions(data).items():
                (d / "load" / regression).write_bytes(content)
    # the pipeline fuzz_process runs: NOPE iterations, bad pixels, background, flat,
    # saturation and loss-of-lock detection all on, so that frames reach every branch
    pipe = fwfs_rt.Pipeline(sensor, dm, seed="mvm-slopes", iterations=2, gain=0.4, background=background,
                            flat=flat, bad_pixels=bad, saturation=5e3, max_saturated=0.05, lock_factor=3.0,
                            lock_frames=2, lock_memory=4, telemetry=4, telemetry_frames=True)
    pipe.save(d / "process.fits", overwrite=True)
    frames = []
    for k in range(6):
        phase = dm.phase(0.3 * (k + 1) * rng.normal(size=dm.actuators))
        frames.append(1e3 * sensor.intensity(phase) * flat + background)
    f = frames[0].copy()
    f[N // 2, N // 4] = np.nan
    frames.append(f)                           # NaN on a good pixel: refused
    f = frames[1].copy()
    f[0, 1] = np.inf
    frames.append(f)                           # inf on a bad pixel: ignored
    frames += [np.full((N, N), 1e4), np.zeros((N, N)), -frames[2], 1e30 * frames[3], background.copy()]
    for k, f in enumerate(frames):
        (d / "process" / f"frame_{k}").write_bytes(np.asarray(f, np.float32).tobytes())
    (d / "process" / "sequence").write_bytes(np.asarray(frames[:4], np.float32).tobytes())
    return d


if __name__ == "__main__":
    print(write(sys.argv[1] if len(sys.argv) > 1 else "fuzz_corpus"))
