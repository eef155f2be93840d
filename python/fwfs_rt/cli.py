"""The ``fwfs-rt`` command line (``python -m fwfs_rt``).

One sub-parser and one ``_cmd_<name>(args, parser)`` function per subcommand; the
function returns the exit status. Invalid arguments end with ``parser.error`` (usage,
a message naming the argument, exit status 2), never a traceback.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

__all__ = ["main", "build_parser"]

PROG = "fwfs-rt"


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="draw every catalogue sensor's mask and detector frame for one von Karman phase",
        description="Build the mask catalogue for an N x N grid and a D-pixel pupil, draw one "
                    "von Karman phase screen (8 m telescope, r0 = 0.15 m, L0 = 25 m, scaled "
                    "to the requested rms) and write <output>/demo_sensors.png.",
    )
    p.add_argument("--N", type=int, default=128, metavar="N",
                   help="grid size [pixels] (default: %(default)s)")
    p.add_argument("--D", type=float, default=32.0, metavar="D",
                   help="pupil diameter [pixels], 0 < D <= N; separated pupil images need "
                        "N >= 2 D, the Zernike sensor N >= 4 D (default: %(default)g)")
    p.add_argument("--rms", type=float, default=1.0, metavar="RAD",
                   help="phase rms over the pupil [rad], >= 0 (default: %(default)g)")
    p.add_argument("--seed", type=int, default=1,
                   help="seed of the phase screen, >= 0 (default: %(default)s)")
    p.add_argument("--output", type=pathlib.Path, default=pathlib.Path("fwfs_rt_out"),
                   metavar="DIR", help="output folder, created if missing (default: %(default)s)")
    p.set_defaults(func=_cmd_demo, parser=p)


def build_parser() -> argparse.ArgumentParser:
    """The ``fwfs-rt`` parser with its subcommands."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog=PROG, description="Wavefront reconstruction for Fourier-type wavefront sensors.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_demo(subparsers)
    return parser


def _cmd_demo(args, parser: argparse.ArgumentParser) -> int:
    from ._checks import integer, real_number

    try:
        N = integer("--N", args.N, minimum=2)
        D = real_number("--D", args.D, minimum=0.0, maximum=N, strict_minimum=True)
        rms = real_number("--rms", args.rms, minimum=0.0)
        seed = integer("--seed", args.seed, minimum=0)
    except ValueError as e:
        parser.error(str(e))
    out_dir = args.output
    if out_dir.exists() and not out_dir.is_dir():
        parser.error(f"--output: {str(out_dir)!r} exists and is not a folder")

    from . import masks
    from .atmosphere import von_karman_phase
    from .plots import sensor_gallery
    from .pupil import disc_pupil

    try:
        pupil = disc_pupil(N, D)
        if not pupil.any():
            raise ValueError(f"--D: a pupil of {D:g} pixels covers no pixel of the grid; "
                             f"expected a larger D")
        catalogue = masks.catalogue(N, D)
        phase = von_karman_phase(N, D, rms=rms, seed=seed)
    except ValueError as e:
        msg = str(e)
        parser.error(msg if msg.startswith("--") else f"--N {N} --D {D:g}: {msg}")
    if N < 2 * D:
        print(f"{PROG} demo: note: N < 2 D, so the pupil images of the separated-image "
              f"sensors overlap", file=sys.stderr)

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{PROG} demo: error: --output: cannot create {str(out_dir)!r}: {e.strerror}",
              file=sys.stderr)
        return 1
    path = sensor_gallery(pupil, phase, catalogue, out_dir / "demo_sensors.png", D=D)
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``fwfs-rt`` with `argv` (default ``sys.argv[1:]``); returns the exit status.
    Invalid arguments raise SystemExit(2) after printing the usage and the error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.func(args, args.parser)
