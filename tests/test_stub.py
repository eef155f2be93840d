"""The type stub python/fwfs_rt/_core.pyi declares exactly what the extension exports."""

import ast
from pathlib import Path

import fwfs_rt
from fwfs_rt import _core


def test_stub_matches_the_extension():
    stub = Path(fwfs_rt.__file__).with_name("_core.pyi")
    if not stub.exists():   # an installed wheel may carry the stub elsewhere
        stub = Path(__file__).resolve().parents[1] / "python" / "fwfs_rt" / "_core.pyi"
    tree = ast.parse(stub.read_text())
    declared = {n.name for n in tree.body if isinstance(n, (ast.ClassDef, ast.FunctionDef))
                and not n.name.startswith("_")}
    declared |= {n.target.id for n in tree.body if isinstance(n, ast.AnnAssign)}   # constants
    exported = {n for n in dir(_core) if not n.startswith("_")}
    assert declared == exported, (sorted(exported - declared), sorted(declared - exported))
