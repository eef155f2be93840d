"""Calibration files in FITS (fwfs_rt.calibration_file, cpp/include/fwfs/calibration_file.hpp,
docs/calibration_file.md): Python round trips of every seed kind in both precisions, bit
for bit; the file opens and verifies in plain astropy; every kind of damage (truncation,
an altered data byte, a header edited without its checksum, a wrong identity or version,
a dropped HDU, a resized array, ...) is refused by both readers with a message naming the
file and what is wrong; and across languages: the C++ loader reads what Python wrote (a
checksum of every array, masks in FFT order, printed by tests/cpp/test_calibration_file.cpp
and recomputed here), a pipeline runs on it, C++ writes it back and Python reads the same
calibration and the same header cards. The C++ program is built once, with AddressSanitizer
and UBSan, so that every C++ run is also a leak and memory check."""

import os
import shutil
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from astropy.io import fits

import fwfs_rt
from fwfs_rt.calibration_file import FORMAT, VERSION, read_calibration, write_calibration
from conftest import cmake_build

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N, D = 32, 8            # separated pyramid images, 8 x 8 pupil box = 8 subapertures
MANDATORY = {"SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "EXTEND", "XTENSION",
             "PCOUNT", "GCOUNT"}

OPTIONS = dict(iterations=2, alpha=3.0, prior=0.3, gain=0.1 + 0.2, leak=1e-3,
               clip=1.2345678901234567e-5, saturation=65535.0, max_saturated=0.01,
               telemetry=16, telemetry_frames=True, lock_factor=3.5, lock_frames=4, lock_memory=60)


def make_cal(seed, dtype, n=N, full=True, rng_seed=0, row_width=-1):
    """A calibration dict (random R, taps, references and, with row_width >= 0, packed
    row-global operators of arbitrary lengths: the file checks lengths against its own
    header, the pipeline against its geometry)."""
    rng = np.random.default_rng(rng_seed)
    t = np.dtype(dtype)
    pupil = fwfs_rt.disc_pupil(n, D)
    if n % 2:        # an odd grid, where centred and FFT order differ by more than a swap
        m = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
        m[0, 0] = complex(-0.0, 0.0)
        masks = fwfs_rt.MaskSet((m,), [1.0], name="random 'odd'")
    else:
        masks = fwfs_rt.masks.pyramid(n, n // 4)
    dm = fwfs_rt.FriedDM(D, pupil)
    active = np.flatnonzero(dm.active.ravel())
    cal = dict(dtype=dtype, n=n, pupil=pupil, masks=masks, subapertures=D, active=active,
               influence="bilinear" if full else "gaussian", coupling=0.15 if full else 0.2,
               mirror_regularisation=1e-6, mirror_shift=(0.0, 0.0), frozen=np.zeros(0, np.int64),
               background=None, flat=None, bad_pixels=None, seed=seed,
               options=dict(OPTIONS), fft=dict(threads=1, planner="estimate"))
    if full:
        bg = rng.normal(scale=1e-3, size=(n, n))
        bg[0, :3] = -0.0, 5e-324, 1.2345678901234567e-7       # signed zero, subnormal
        cal["background"] = bg
        cal["flat"] = 1.0 + 0.01 * rng.random((n, n))
        bp = np.zeros((n, n), bool)
        bp[0, 0] = bp[n // 2, n // 2 + 1] = True
        cal["bad_pixels"] = bp
        # a re-registered mirror with a stuck actuator (fwfs_rt.registration)
        cal["mirror_shift"] = (-0.125, 0.4987654321)
        cal["frozen"] = active[[3, 10]].astype(np.int64)
    na = len(active)
    if seed == "pcured":
        cal["taps_x"] = rng.normal(size=5)
        cal["taps_y"] = rng.normal(size=7)
        cal["reference_x"] = rng.normal(size=(D, D)).astype(t)
        cal["reference_y"] = rng.normal(size=(D, D)).astype(t)
        cal["domains"] = 2
        cal["row_width"] = row_width
        cal["row_x"] = rng.normal(size=37) if row_width >= 0 else None
        cal["row_y"] = rng.normal(size=41) if row_width >= 0 else None
        if row_width >= 0:
            cal["row_x"][:2] = -0.0, 5e-324                   # signed zero, subnormal
    else:
        length = n * n if seed == "mvm" else 2 * int((pupil > 0).sum())
        R = (1e-3 * rng.normal(size=(na, length))).astype(t)
        R[0, :2] = -0.0, np.finfo(t).smallest_subnormal
        cal["R"] = R
        cal["reference"] = rng.random(length).astype(t)
    return cal


CASES = {
    "mvm-float32": ("mvm", "float32", N, True),
    "mvm-float64": ("mvm", "float64", N, True),
    "mvm-slopes-float32": ("mvm-slopes", "float32", N, True),
    "pcured-float32": ("pcured", "float32", N, True),
    "pcured-float64": ("pcured", "float64", N, True),
    "pcured-rows-float32": ("pcured", "float32", N, True, 1),
    "pcured-rows-float64": ("pcured", "float64", N, False, 0),
    "odd-grid-float64": ("mvm", "float64", 31, False),   # no optional HDU, custom masks
}


def case(name):
    seed, dtype, n, full, *width = CASES[name]
    return make_cal(seed, dtype, n=n, full=full, row_width=width[0] if width else -1)


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same(a, b):
    """Every key equal, arrays bit for bit (dtype, shape, bytes)."""
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = a[k], b[k]
        if k == "masks":
            assert (x.name, x.channels) == (y.name, y.channels)
            assert all(same_bits(p, q) for p, q in zip(x.masks, y.masks)), "masks"
            for f in ("weights", "images", "slope_x", "slope_y"):
                u, v = getattr(x, f), getattr(y, f)
                assert (u is None) == (v is None) and (u is None or same_bits(u, v)), f
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if k in ("active", "frozen"):    # any integer type in, int64 out
                assert same_bits(np.asarray(x, np.int64), y), k
            else:
                assert same_bits(x, y), k
        else:
            assert type(x) is type(y) and x == y, k
            if isinstance(x, dict):
                assert all(type(x[j]) is type(y[j]) for j in x), k


# ---- Python ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(CASES))
def test_round_trip_bit_for_bit(tmp_path, name):
    cal = case(name)
    path = tmp_path / "cal.fits"
    write_calibration(path, cal)
    back = read_calibration(path)
    assert_same(cal, back)
    assert back["masks"].parameters == {}          # the mask set's description is not stored
    if cal["seed"] == "pcured":
        assert "R" not in back and "reference" not in back
    else:
        assert "taps_x" not in back and "domains" not in back


def test_opens_and_verifies_in_plain_astropy(tmp_path):
    cal = case("mvm-float32")
    path = tmp_path / "cal.fits"
    write_calibration(path, cal)
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # a checksum mismatch is a warning there
        with fits.open(path, checksum=True) as hdul:
            hdul.verify("exception")
            assert all("CHECKSUM" in h.header and "DATASUM" in h.header for h in hdul)
            assert [h.name for h in hdul] == ["PRIMARY", "PUPIL", "MASK_RE", "MASK_IM", "WEIGHTS",
                                             "IMAGES", "SLOPE_X", "SLOPE_Y", "ACTIVE", "FROZEN", "BACKGRND",
                                             "FLAT", "BADPIX", "R", "REF"]
            h = hdul[0].header
            assert hdul[0].data is None
            assert (h["FWFSFMT"], h["FWFSVER"], h["SEED"], h["DTYPE"]) == (FORMAT, VERSION, "mvm",
                                                                           "float32")
            assert (h["N"], h["NCHAN"], h["NIMAGES"], h["NSUB"]) == (N, 1, 4, D)
            assert (h["NACT"], h["SIGLEN"]) == (len(cal["active"]), N * N)
            assert h["GAIN"] == cal["options"]["gain"] and h["CLIP"] == cal["options"]["clip"]
            assert "[rad]" in h.comments["CLIP"]
            # the masks as users see them: centred, zero frequency at pixel N//2
            ms = cal["masks"]
            assert same_bits(hdul["MASK_RE"].data.astype(float),
                             np.stack([m.real for m in ms.masks]))
            assert hdul["MASK_IM"].header["ORDER"] == "centred"
            assert hdul["MASK_IM"].header["CRPIX1"] == N // 2 + 1
            assert hdul["IMAGES"].header["BUNIT"] == "pixel" and hdul["R"].header["BUNIT"] == "rad"
            assert hdul["R"].data.dtype == np.dtype(">f4")
            assert hdul["PUPIL"].data.dtype == np.dtype(">f8")
            assert hdul["BADPIX"].header["BITPIX"] == 8 and hdul["ACTIVE"].header["BITPIX"] == 32


def test_write_refuses_bad_calibrations_and_leaves_nothing(tmp_path):
    path = tmp_path / "cal.fits"
    good = case("mvm-float32")
    bad = []
    c = dict(good)
    del c["flat"]
    bad.append((c, "missing ['flat']"))
    c = dict(good, taps_x=np.ones(3))
    bad.append((c, "unexpected ['taps_x']"))
    bad.append((dict(good, R=good["R"][:, :-1]), "R: expected shape"))
    bad.append((dict(good, active=good["active"][::-1]), "active: expected strictly increasing"))
    bad.append((dict(good, options=dict(OPTIONS, gain=float("nan"))), "options.gain"))
    bad.append((dict(good, options=dict(OPTIONS, telemetry=2.0)), "options.telemetry"))
    bad.append((dict(good, fft=dict(threads=1, planner="fast")), "fft.planner"))
    bad.append((dict(good, dtype="float16"), "dtype"))
    bad.append((dict(good, pupil=good["pupil"][:-1]), "pupil: expected shape (32, 32)"))
    bad.append((dict(good, background=np.full((N, N), np.inf)), "background: must be finite"))
    ms = good["masks"]
    accented = fwfs_rt.MaskSet(ms.masks, ms.weights, name="caf\u00e9")
    bad.append((dict(good, masks=accented), "masks.name"))
    for cal, words in bad:
        with pytest.raises(ValueError, match=None) as e:
            write_calibration(path, cal)
        assert words in str(e.value), (words, str(e.value))
    write_calibration(path, good)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_calibration(path, good)
    write_calibration(path, dict(good, options=dict(OPTIONS, gain=0.5)), overwrite=True)
    assert read_calibration(path)["options"]["gain"] == 0.5
    assert sorted(os.listdir(tmp_path)) == ["cal.fits"]            # no temporary file left


# ---- damaged files ----------------------------------------------------------------------

def _rewrite(src, dst, edit):
    """dst: src with `edit(hdul)` applied and every checksum recomputed (so that only the
    edit itself is wrong)."""
    with fits.open(src, memmap=False) as hdul:
        edit(hdul)
        hdul.writeto(dst, checksum=True)


def _cut(src, dst, size):
    with open(src, "rb") as f:
        data = f.read()
    with open(dst, "wb") as f:
        f.write(data[:size])


def _flip_data_byte(src, dst, hdu):
    with fits.open(src) as hdul:
        info = hdul.fileinfo(hdul.index_of(hdu))
    with open(src, "rb") as f:
        data = bytearray(f.read())
    data[info["datLoc"] + 1001] ^= 0x10
    with open(dst, "wb") as f:
        f.write(bytes(data))


def _edit_header_keep_checksum(src, dst):
    """GAIN changed with astropy; the header written back in place with its old CHECKSUM."""
    shutil.copy(src, dst)
    with fits.open(dst) as hdul:
        h = hdul[0].header.copy()
    old = h.tostring()
    h["GAIN"] = 0.5
    new = h.tostring()
    assert len(new) == len(old) and new != old
    with open(dst, "r+b") as f:
        f.write(new.encode("ascii"))


def _drop(name):
    return lambda hdul: hdul.pop(hdul.index_of(name))


def _set_primary(key, value):
    def edit(hdul):
        hdul[0].header[key] = value
    return edit


def _resize_r(hdul):
    hdul["R"].data = hdul["R"].data[:, :-1].copy()


def _r_as_float64(hdul):
    hdul["R"].data = hdul["R"].data.astype(np.float64)


def _add_unknown(hdul):
    hdul.append(fits.ImageHDU(np.zeros(3), name="NOTES"))


def _no_checksums(src, dst):
    with fits.open(src, memmap=False) as hdul:
        for h in hdul:
            for k in ("CHECKSUM", "DATASUM"):
                h.header.remove(k, ignore_missing=True)
        hdul.writeto(dst, checksum=False)


# name -> (make(src, dst), words both readers' messages contain)
DAMAGE = {
    "truncated-mid-record": (lambda s, d: _cut(s, d, os.path.getsize(s) - 1000), ["truncated"]),
    "truncated-whole-record": (lambda s, d: _cut(s, d, os.path.getsize(s) - 2880), ["truncated"]),
    "data-byte-flipped": (lambda s, d: _flip_data_byte(s, d, "R"),
                          ["(R)", "DATASUM", "does not match"]),
    "header-edited": (_edit_header_keep_checksum, ["(PRIMARY)", "CHECKSUM", "does not match"]),
    "no-checksums": (_no_checksums, ["(PRIMARY)", "DATASUM", "missing"]),
    "wrong-format": (lambda s, d: _rewrite(s, d, _set_primary("FWFSFMT", "something else")),
                     ["FWFSFMT", "fwfs_rt calibration", "something else"]),
    "wrong-version": (lambda s, d: _rewrite(s, d, _set_primary("FWFSVER", 4)),
                      ["FWFSVER", "versions 1 to 3", "version 4"]),
    "version-zero": (lambda s, d: _rewrite(s, d, _set_primary("FWFSVER", 0)),
                     ["FWFSVER", "versions 1 to 3", "version 0"]),
    "version-as-text": (lambda s, d: _rewrite(s, d, _set_primary("FWFSVER", "2")),
                        ["FWFSVER", "expected an integer"]),
    "required-hdu-dropped": (lambda s, d: _rewrite(s, d, _drop("R")), ["missing HDU R"]),
    "optional-hdu-dropped": (lambda s, d: _rewrite(s, d, _drop("FLAT")),
                             ["missing HDU FLAT", "HASFLAT = T"]),
    "array-resized": (lambda s, d: _rewrite(s, d, _resize_r),
                      ["HDU R", "expected shape (69, 1024) (NACT, SIGLEN), got (69, 1023)"]),
    "size-keyword-changed": (lambda s, d: _rewrite(s, d, _set_primary("NACT", 68)),
                             ["HDU", "expected shape (68,) (NACT,), got (69,)"]),
    "wrong-precision": (lambda s, d: _rewrite(s, d, _r_as_float64),
                        ["HDU R", "expected BITPIX = -32, got -64"]),
    "unknown-hdu": (lambda s, d: _rewrite(s, d, _add_unknown), ["unknown EXTNAME 'NOTES'"]),
    "gaussian-misspelt": (lambda s, d: _rewrite(s, d, _set_primary("INFLUENC", "gauss")),
                          ["INFLUENC", "'gauss'"]),
    "another-fits-file": (lambda s, d: fits.PrimaryHDU(np.zeros((4, 4))).writeto(d, checksum=True),
                          ["FWFSFMT", "is missing"]),
}


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("good") / "good.fits"
    write_calibration(path, case("mvm-float32"))
    return path


@pytest.fixture(scope="module")
def damaged(tmp_path_factory, good_file):
    d = tmp_path_factory.mktemp("damaged")
    out = {}
    for name, (make, _) in DAMAGE.items():
        out[name] = d / f"{name}.fits"
        make(good_file, out[name])
    return out


@pytest.mark.parametrize("name", sorted(DAMAGE))
def test_python_refuses_damaged_files(damaged, name):
    path = damaged[name]
    with pytest.raises(ValueError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg
    for w in DAMAGE[name][1]:
        assert w in msg, (w, msg)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.fits"):
        read_calibration(tmp_path / "nothere.fits")


def test_missing_extra_is_named():
    code = textwrap.dedent("""
        import sys
        sys.modules["astropy"] = None
        from fwfs_rt.calibration_file import read_calibration
        try:
            read_calibration("x.fits")
        except ImportError as e:
            print(e)
    """)
    res = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "calibration files needs astropy" in res.stdout and "fwfs_rt[fits]" in res.stdout


# ---- C++ --------------------------------------------------------------------------------

def _wsum(a) -> int:
    """The C++ program's checksum of an array's bytes (see wsum there)."""
    b = np.ascontiguousarray(a).tobytes()
    b += b"\0" * (-len(b) % 8)
    w = np.frombuffer(b, "<u8")
    i = np.arange(1, len(w) + 1, dtype=np.uint64)
    z = w + i * np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z ^= z >> np.uint64(31)
    return int(z.sum(dtype=np.uint64))


def expected_summary(cal, T) -> dict:
    """What `test_calibration_file dump FILE T` prints for `cal`: arrays as count and
    checksum, R and the references converted to T, masks in FFT order."""
    t = np.float32 if T == "float" else np.float64
    ms = cal["masks"]
    none = np.zeros(0)
    arrays = {
        "masks": np.stack(ms.fft_order()), "weights": ms.weights,
        "images": none if ms.images is None else ms.images,
        "slope_x": none if ms.slope_x is None else ms.slope_x,
        "slope_y": none if ms.slope_y is None else ms.slope_y,
        "pupil": cal["pupil"], "active": np.asarray(cal["active"], np.int32),
        "frozen": np.asarray(cal["frozen"], np.int32),
        "background": none if cal["background"] is None else cal["background"],
        "flat": none if cal["flat"] is None else cal["flat"],
        "bad_pixels": none if cal["bad_pixels"] is None else cal["bad_pixels"].astype(np.uint8),
    }
    for k in ("R", "reference", "reference_x", "reference_y"):
        arrays[k] = np.asarray(cal[k]).astype(t) if k in cal else none
    for k in ("taps_x", "taps_y", "row_x", "row_y"):
        arrays[k] = none if cal.get(k) is None else cal[k]
    out = {k: f"{np.asarray(a).size} {_wsum(a)}" for k, a in arrays.items()}
    o = cal["options"]
    out.update(n=str(cal["n"]), seed=cal["seed"], mask_name=ms.name, channels=str(ms.channels),
               subapertures=str(cal["subapertures"]), influence=cal["influence"],
               domains=str(cal.get("domains", 1)), row_width=str(cal.get("row_width", -1)),
               iterations=str(o["iterations"]),
               telemetry=str(o["telemetry"]), telemetry_frames=str(int(o["telemetry_frames"])),
               lock_frames=str(o["lock_frames"]), lock_memory=str(o["lock_memory"]),
               fft_threads=str(cal["fft"]["threads"]), fft_planner=cal["fft"]["planner"])
    reals = {"coupling": cal["coupling"], "mirror_regularisation": cal["mirror_regularisation"],
             "mirror_shift_y": cal["mirror_shift"][0], "mirror_shift_x": cal["mirror_shift"][1]}
    reals.update({k: o[k] for k in ("alpha", "prior", "gain", "leak", "clip", "saturation",
                                    "max_saturated", "lock_factor")})
    return out, reals


def parse_summary(text) -> dict:
    return dict(line.partition(" ")[::2] for line in text.splitlines())


@pytest.fixture(scope="module")
def cpp(tmp_path_factory):
    """tests/cpp/test_calibration_file, built with ASan + UBSan: a function running it
    (leaks reported at exit fail the run)."""
    if shutil.which("cmake") is None:
        pytest.fail("cmake is not on PATH: the set-up command installs it")
    build = tmp_path_factory.mktemp("cpp_fits")
    gen = ["-G", "Ninja"] if shutil.which("ninja") else []
    flags = "-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all"
    for cmd in (["cmake", "-S", os.path.join(ROOT, "tests", "cpp"), "-B", str(build), *gen,
                 "-DCMAKE_BUILD_TYPE=Debug", f"-DCMAKE_CXX_FLAGS={flags}"],
                ["cmake", "--build", str(build), "--target", "test_calibration_file",
                 "--parallel", str(os.cpu_count() or 2)]):
        res = subprocess.run(cmd, capture_output=True, text=True)
        assert res.returncode == 0, f"{' '.join(cmd)} failed:\n{res.stdout}\n{res.stderr}"
    exe = str(build / "test_calibration_file")
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1")

    def run(*args):
        return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, env=env,
                              timeout=120)
    return run


def test_cpp_selftest(cpp, tmp_path):
    res = cpp("selftest", tmp_path)
    assert res.returncode == 0 and "0 failed" in res.stdout, res.stdout + res.stderr


@pytest.mark.parametrize("name", sorted(CASES))
def test_cpp_reads_what_python_wrote(cpp, tmp_path, name):
    cal = case(name)
    path = tmp_path / "py.fits"
    write_calibration(path, cal)
    native = "float" if cal["dtype"] == "float32" else "double"
    for T in (native, "double" if native == "float" else "float"):   # and converted
        res = cpp("dump", path, T)
        assert res.returncode == 0, res.stdout + res.stderr
        got = parse_summary(res.stdout)
        want, reals = expected_summary(cal, T)
        for k, v in want.items():
            assert got.get(k) == v, (T, k, got.get(k), v)
        for k, v in reals.items():
            assert float(got[k]) == v, (T, k, got[k], v)


def _cards(path):
    with fits.open(path) as hdul:
        return [[(c.keyword, c.value, "" if c.keyword in MANDATORY else c.comment)
                 for c in h.header.cards if c.keyword not in ("CHECKSUM", "DATASUM")] for h in hdul]


@pytest.mark.parametrize("name", sorted(CASES))
def test_python_reads_what_cpp_wrote(cpp, tmp_path, name):
    cal = case(name)
    src, dst = tmp_path / "py.fits", tmp_path / "cpp.fits"
    write_calibration(src, cal)
    res = cpp("copy", src, dst, "float" if cal["dtype"] == "float32" else "double")
    assert res.returncode == 0, res.stdout + res.stderr
    assert_same(read_calibration(src), read_calibration(dst))
    assert_same(cal, read_calibration(dst))
    assert _cards(src) == _cards(dst)          # the same layout, card for card
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with fits.open(dst, checksum=True) as hdul:
            hdul.verify("exception")


@pytest.mark.parametrize("name", ["mvm-float32", "mvm-slopes-float32", "pcured-float64"])
def test_cpp_pipeline_runs_on_a_python_file(cpp, tmp_path, name):
    cal = case(name)
    path = tmp_path / "py.fits"
    write_calibration(path, cal)
    res = cpp("run", path, "float" if cal["dtype"] == "float32" else "double")
    assert res.returncode == 0, res.stdout + res.stderr
    status, _, na, _, finite = res.stdout.split()[1:6]
    assert status in ("ok", "seed_only"), res.stdout
    assert int(na) == len(cal["active"]) and finite == "1", res.stdout


@pytest.mark.parametrize("name", sorted(DAMAGE))
def test_cpp_refuses_damaged_files(cpp, damaged, name):
    path = damaged[name]
    res = cpp("dump", path, "float")
    assert res.returncode == 3 and res.stdout.startswith("refused: load_calibration"), \
        res.stdout + res.stderr
    assert str(path) in res.stdout
    for w in DAMAGE[name][1]:
        assert w in res.stdout, (w, res.stdout)


def _set_array(hdu, index, value):
    def edit(hdul):
        data = hdul[hdu].data.copy()
        data[index] = value
        hdul[hdu].data = data
    return edit


# What the libFuzzer target tests/fuzz/fuzz_calibration found or probes (files with valid
# checksums whose values the pipeline cannot run), refused by the C++ loader with a
# message naming the file and the HDU or keyword. name -> (edit, words in the message)
FUZZ_FOUND = {
    # found: a NaN pupil pixel passed the loader and the pipeline refused it without
    # naming the file ("pupil: must be finite")
    "nan-in-pupil": (_set_array("PUPIL", (3, 3), np.nan), ["HDU PUPIL", "value 99", "not finite"]),
    "inf-in-r": (_set_array("R", (0, 5), np.inf), ["HDU R", "value 5", "not finite"]),
    # counts a damaged file must not make the loader obey (memory, threads, time)
    "telemetry-huge": (_set_primary("TELEMTRY", 2**31 - 1), ["TELEMTRY", "MiB", "expected at most"]),
    "iterations-huge": (_set_primary("ITERS", 10**6), ["ITERS", "[0, 10000]", "1000000"]),
    "iterations-negative": (_set_primary("ITERS", -1), ["ITERS", "[0, 10000]", "-1"]),
    "fft-threads-huge": (_set_primary("FFTTHRDS", 10**6), ["FFTTHRDS", "[1, 1024]"]),
    # option ranges of fwfs::Pipeline, named by their keyword
    "leak-out-of-range": (_set_primary("LEAK", 2.0), ["LEAK", "a leak in [0, 1]", "2.0"]),
    "lock-factor-below-one": (_set_primary("LOCKFAC", 0.5), ["LOCKFAC", "0 (off) or a factor > 1"]),
    "gain-negative": (_set_primary("GAIN", -0.1), ["GAIN", "a gain >= 0"]),
    "telemetry-zero": (_set_primary("TELEMTRY", 0), ["TELEMTRY", "[1, "]),
    "mirror-regularisation-negative": (_set_primary("MIRREG", -1.0), ["MIRREG", "a value >= 0"]),
    # the mirror's registration and frozen actuators (format version 2)
    "mirror-shift-huge": (_set_primary("MIRSHFTX", 1e5), ["MIRSHFTX", "a shift of at most 10000 pixels"]),
    "frozen-not-active": (_set_array("FROZEN", 1, 0), ["HDU FROZEN", "indices of active actuators"]),
    "frozen-count-too-large": (_set_primary("NFROZEN", 10**6), ["NFROZEN", "[0, 69]"]),
}


@pytest.mark.parametrize("name", sorted(FUZZ_FOUND))
def test_python_refuses_what_the_fuzzer_found(good_file, tmp_path, name):
    """The Python reader refuses the same files (valid checksums) as the C++ loader,
    naming the file and the same HDU or keyword."""
    edit, words = FUZZ_FOUND[name]
    path = tmp_path / f"{name}.fits"
    _rewrite(good_file, path, edit)
    with pytest.raises(ValueError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("name", sorted(FUZZ_FOUND))
def test_cpp_refuses_what_the_fuzzer_found(cpp, good_file, tmp_path, name):
    edit, words = FUZZ_FOUND[name]
    path = tmp_path / f"{name}.fits"
    _rewrite(good_file, path, edit)
    res = cpp("dump", path, "float")
    assert res.returncode == 3 and res.stdout.startswith("refused: load_calibration"), \
        res.stdout + res.stderr
    assert str(path) in res.stdout
    for w in words:
        assert w in res.stdout, (w, res.stdout)


CONSUMER_CMAKE = """cmake_minimum_required(VERSION 3.18)
project(fits_consumer LANGUAGES CXX)
find_package(fwfs_rt 0.1 REQUIRED COMPONENTS fits)
add_executable(consumer consumer.cpp)
target_link_libraries(consumer PRIVATE fwfs_rt::fits)
"""
CONSUMER_CPP = """#include <fwfs/calibration_file.hpp>
#include <cstdio>
int main(int, char** argv) {
  const auto c = fwfs::load_calibration<float>(argv[1]);
  std::printf("n %d actuators %zu seed %s\\n", c.n, c.mirror.active.size(),
              fwfs::to_string(c.seed));
}
"""


def test_installed_package_exports_fits(installed, tmp_path):
    """cmake --install puts fwfs_rt::fits and FindCFITSIO.cmake in the package;
    find_package(fwfs_rt COMPONENTS fits) in another project finds cfitsio, and a program
    linked with fwfs_rt::fits loads a file Python wrote."""
    prefix, src = installed, tmp_path / "consumer"
    src.mkdir()
    (src / "CMakeLists.txt").write_text(CONSUMER_CMAKE)
    (src / "consumer.cpp").write_text(CONSUMER_CPP)
    cmake_build(src, tmp_path / "build", f"-DCMAKE_PREFIX_PATH={prefix}", build_type="Debug")
    assert (prefix / "include" / "fwfs" / "calibration_file.hpp").is_file()
    assert (prefix / "lib" / "cmake" / "fwfs_rt" / "FindCFITSIO.cmake").is_file()
    cal = case("pcured-float32")
    write_calibration(tmp_path / "cal.fits", cal)
    res = subprocess.run([str(tmp_path / "build" / "consumer"), str(tmp_path / "cal.fits")],
                         capture_output=True, text=True, timeout=60)
    want = ["n", str(N), "actuators", str(len(cal["active"])), "seed", "pcured"]
    assert res.returncode == 0 and res.stdout.split() == want, res.stdout + res.stderr


# ---- the row-global PCuReD operators (format version 3) and the older versions ----------

@pytest.fixture(scope="module")
def rows_file(tmp_path_factory):
    """A real row-global PCuReD pipeline's calibration (N = 32, D = 8, w = 1): its packed
    operators sized by the pipeline's geometry."""
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    rows = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=1, training=100, photons=None)
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=rows, iterations=0, dtype="float32")
    path = tmp_path_factory.mktemp("rows") / "rows.fits"
    pipe.save(path)
    return path, pipe


def test_row_global_file_runs_in_cpp_and_python(cpp, rows_file, tmp_path):
    """Python wrote it; C++ reads the same operators (checksums), builds a pipeline on
    them and writes the file back card for card; Python's pipeline from the file gives
    the same commands bit for bit."""
    path, pipe = rows_file
    cal = read_calibration(path)
    assert cal["row_width"] == 1 and cal["row_x"].size == pipe.calibration["row_x"].size
    res = cpp("dump", path, "float")
    assert res.returncode == 0, res.stdout + res.stderr
    got = parse_summary(res.stdout)
    want, _ = expected_summary(cal, "float")
    for k in ("row_width", "row_x", "row_y", "taps_x", "reference_x"):
        assert got[k] == want[k], (k, got[k], want[k])
    res = cpp("run", path, "float")
    assert res.returncode == 0 and res.stdout.split()[5] == "1", res.stdout + res.stderr
    back = tmp_path / "cpp.fits"
    assert cpp("copy", path, back, "float").returncode == 0
    assert _cards(path) == _cards(back)
    assert_same(cal, read_calibration(back))
    frame = pipe.sensor.intensity(0.2 * pipe.dm.phase(np.ones(pipe.actuators)))
    again = fwfs_rt.Pipeline.load(back)
    assert np.array_equal(again.process(frame).commands, pipe.process(frame).commands)


def _resize(hdu, size):
    def edit(hdul):
        hdul[hdu].data = hdul[hdu].data[:size].copy()
    return edit


def _taps_file_with_rows(hdul):
    """A taps file (ROWWIDTH = -1) carrying row operators nobody asked for."""
    hdul[0].header["ROWWIDTH"] = -1
    del hdul[0].header["NROWX"]
    del hdul[0].header["NROWY"]


def _as_version_2(hdul):
    hdul[0].header["FWFSVER"] = 2
    del hdul[0].header["ROWWIDTH"]
    del hdul[0].header["NROWX"]
    del hdul[0].header["NROWY"]


# malformed operator blocks (valid checksums): name -> (edit, words in both messages)
ROW_DAMAGE = {
    "rows-resized": (_resize("ROW_X", 10), ["HDU ROW_X", "(NROWX,)", "got (10,)"]),
    "rows-count-changed": (lambda h: h[0].header.__setitem__("NROWY", 7), ["HDU ROW_Y", "expected shape (7,)"]),
    "rows-dropped": (_drop("ROW_Y"), ["missing HDU ROW_Y", "ROWWIDTH = 1"]),
    "rows-nan": (_set_array("ROW_X", 2, np.nan), ["HDU ROW_X", "value 2", "not finite"]),
    "rows-inf": (_set_array("ROW_Y", 5, np.inf), ["HDU ROW_Y", "value 5", "not finite"]),
    "rows-width-too-large": (_set_primary("ROWWIDTH", D), ["ROWWIDTH", f"[-1, {D - 1}]", str(D)]),
    "rows-width-below-taps": (_set_primary("ROWWIDTH", -2), ["ROWWIDTH", f"[-1, {D - 1}]"]),
    "rows-count-huge": (_set_primary("NROWX", 10 ** 12), ["NROWX", f"[1, {D ** 3 * 2 * 3}]"]),
    "rows-count-missing": (lambda h: h[0].header.remove("NROWX"), ["NROWX", "is missing"]),
    "rows-in-a-taps-file": (_taps_file_with_rows, ["HDU ROW_X, ROW_Y", "not part of a 'pcured'"]),
    "rows-in-a-version-2-file": (_as_version_2, ["HDU ROW_X, ROW_Y", "not part of a 'pcured'"]),
    "rows-as-float32": (lambda h: h["ROW_X"].__setattr__("data", h["ROW_X"].data.astype(np.float32)),
                        ["HDU ROW_X", "expected BITPIX = -64, got -32"]),
}


@pytest.mark.parametrize("name", sorted(ROW_DAMAGE))
def test_both_readers_refuse_malformed_row_operators(cpp, rows_file, tmp_path, name):
    edit, words = ROW_DAMAGE[name]
    path = tmp_path / f"{name}.fits"
    _rewrite(rows_file[0], path, edit)
    with pytest.raises(ValueError) as e:
        read_calibration(path)
    res = cpp("dump", path, "float")
    assert res.returncode == 3 and res.stdout.startswith("refused: load_calibration"), res.stdout + res.stderr
    for msg in (str(e.value), res.stdout):
        assert str(path) in msg
        for w in words:
            assert w in msg, (w, msg)


def test_operators_of_the_wrong_length_for_the_pupil_are_refused(cpp, rows_file, tmp_path):
    """A file whose packed operators are self-consistent (NROWX matches ROW_X) but not the
    length its pupil's chords need: both readers read it, both pipelines refuse it by name."""
    path = tmp_path / "short.fits"

    def edit(hdul):
        hdul["ROW_X"].data = hdul["ROW_X"].data[:-1].copy()
        hdul[0].header["NROWX"] = hdul["ROW_X"].data.size
    _rewrite(rows_file[0], path, edit)
    cal = read_calibration(path)
    with pytest.raises(ValueError, match="row_x, row_y: expected .* packed coefficients"):
        fwfs_rt.Pipeline.from_calibration(cal)
    res = cpp("run", path, "float")
    assert res.returncode != 0 and "row_x, row_y" in res.stdout + res.stderr, res.stdout + res.stderr


def _as_version(version):
    """Edits a version-3 file into the layout of `version` (1 or 2)."""
    def edit(hdul):
        h = hdul[0].header
        h["FWFSVER"] = version
        h.remove("ROWWIDTH", ignore_missing=True)
        if version < 2:
            for k in ("MIRSHFTY", "MIRSHFTX", "NFROZEN"):
                h.remove(k)
            if "FROZEN" in hdul:
                hdul.pop(hdul.index_of("FROZEN"))
    return edit


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("seed", ["pcured", "mvm"])
def test_older_versions_are_still_read(cpp, tmp_path, version, seed):
    """A file of version 2 (no ROWWIDTH: a taps PCuReD) or 1 (also no mirror shift and no
    frozen actuators) reads, in both readers, as the same calibration with those
    defaults; a pipeline is built from it."""
    cal = make_cal(seed, "float32", full=version >= 2)
    src, old = tmp_path / "new.fits", tmp_path / f"v{version}.fits"
    write_calibration(src, cal)
    _rewrite(src, old, _as_version(version))
    with fits.open(old) as hdul:
        assert hdul[0].header["FWFSVER"] == version and "ROWWIDTH" not in hdul[0].header
    back = read_calibration(old)
    assert_same(cal, back)
    res = cpp("dump", old, "float")
    assert res.returncode == 0, res.stdout + res.stderr
    got = parse_summary(res.stdout)
    want, reals = expected_summary(cal, "float")
    for k, v in want.items():
        assert got.get(k) == v, (k, got.get(k), v)
    for k, v in reals.items():
        assert float(got[k]) == v, (k, got[k], v)
    if seed == "pcured":
        assert back["row_width"] == -1 and got["row_width"] == "-1"
