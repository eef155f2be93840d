"""The mutation harness (bench/mutation.py) stays applicable: every mutant's text is in
its file exactly once, so that a change of the source that moves a mutated line fails
here, in the default run, instead of leaving the harness with a mutant that no longer
applies (the harness itself refuses to run then). Reading files only: no build."""

import importlib.util

import pytest

from conftest import ROOT


def _harness():
    spec = importlib.util.spec_from_file_location("fwfs_bench_mutation", ROOT / "bench" / "mutation.py")
    module = importlib.util.module_from_spec(spec)
    import sys

    sys.modules[spec.name] = module          # dataclasses look the module up while it loads
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    return module


def test_every_mutant_applies_to_todays_source():
    h = _harness()
    assert len(h.MUTANTS) >= 18 and len({m.name for m in h.MUTANTS}) == len(h.MUTANTS)
    assert h.stale_mutants() == []
    for m in h.MUTANTS:
        assert (ROOT / m.path).is_file(), m.path
        assert all((ROOT / t).is_file() for t in m.tests), (m.name, m.tests)


def test_a_stale_mutant_is_an_error(monkeypatch):
    h = _harness()
    gone = h.Mutant("gone", h.H + "nope.hpp", "text the source does not have", "x", "none", h.T_NOPE)
    monkeypatch.setattr(h, "MUTANTS", [*h.MUTANTS, gone])
    assert [line.split(":")[0].strip() for line in h.stale_mutants()] == ["gone"]
    with pytest.raises(SystemExit, match="gone"):      # before any copy or build
        h.main(["nope-alpha"])
    with pytest.raises(SystemExit, match="unknown mutants"):
        h.main(["no-such-mutant"])
