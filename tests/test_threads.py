"""The GIL is released while the core computes, and sensors are safe to build and run
from several Python threads (FFTW planning is serialised inside the core)."""

import threading

import numpy as np

import fwfs_rt

from conftest import CATALOGUE, smooth_phase


def test_sensors_built_and_run_in_threads_agree_with_serial(pupil):
    phi = smooth_phase(pupil, 1.0, seed=11)
    names = ["pyramid", "cone", "two_roofs", "bio_edge_grey"]
    serial = {n: fwfs_rt.Sensor(pupil, CATALOGUE[n], dtype="float64").intensity(phi)
              for n in names}
    results, errors = {}, []

    def work(name):
        try:
            s = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype="float64", planner="measure")
            for _ in range(20):
                results[name] = s.intensity(phi)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(n,)) for n in names]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for n in names:
        np.testing.assert_allclose(results[n], serial[n], rtol=0, atol=1e-13)


def test_multithreaded_fftw_matches_single_thread(pupil):
    phi = smooth_phase(pupil, 1.0, seed=12)
    one = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64", threads=1)
    two = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64", threads=2)
    np.testing.assert_allclose(two.intensity(phi), one.intensity(phi), rtol=0, atol=1e-13)


def test_wisdom_file_is_written_and_reused(pupil, tmp_path):
    wisdom = tmp_path / "fftw.wisdom"
    a = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", wisdom_file=str(wisdom))
    assert wisdom.is_file() and "fftw" in wisdom.read_text()
    b = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", wisdom_file=str(wisdom))
    phi = smooth_phase(pupil, 1.0, seed=13)
    np.testing.assert_allclose(a.intensity(phi), b.intensity(phi), rtol=0, atol=1e-6)


def test_fft_plan_is_described(pupil):
    s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", planner="estimate")
    assert "dft" in s.fft_plan
    assert s.fft_may_allocate is False   # 64 = 2^6, estimated plans: no buffered solver
    odd = fwfs_rt.Sensor(fwfs_rt.disc_pupil(74, 20), fwfs_rt.masks.pyramid(74, 18),
                         dtype="float32", planner="estimate")
    assert odd.fft_may_allocate is True  # prime factor 37: generic/Rader codelets
