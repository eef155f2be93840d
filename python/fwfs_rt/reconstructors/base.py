"""The interface every reconstructor shares: a frame in, mirror commands out.

A reconstructor is calibrated when it is made (on a sensor model and a mirror, or from
frames measured on the instrument), applied frame by frame, and saved to a file from
which :meth:`Reconstructor.load` rebuilds it on the same sensor grid and mirror without
recalibrating:

    rec = fwfs_rt.MVM(sensor, dm)                 # calibration
    commands = rec.reconstruct(frame)             # (actuators,) [rad at the sensing wavelength]
    rec.save("mvm.npz"); rec = fwfs_rt.MVM.load("mvm.npz", sensor, dm)

Commands are the mirror's (its ``phase(commands)`` is the reconstructed phase [rad]).
Frames are detector frames (N, N), background subtracted. After each call a
reconstructor reports :attr:`last_status` (``"ok"`` or why a frame was refused or a
solver stopped early) and :attr:`last_timings` (seconds spent in each of its parts in
that call); :meth:`reset` forgets whatever it carries from one frame to the next.
"""

from __future__ import annotations

import abc
import pathlib

import numpy as np

__all__ = ["Reconstructor", "read_saved", "check_saved"]

#: Version of the saved-file layout (``.npz``), written into every file.
FORMAT_VERSION = 1


class Reconstructor(abc.ABC):
    """Frame in, commands out (see the module docstring).

    Subclasses set ``sensor`` (the model they were calibrated on), ``dm`` (the
    :class:`fwfs_rt.FriedDM` whose commands they return) and implement
    :meth:`reconstruct`, :meth:`_arrays` and :meth:`_from_arrays`, and name
    :attr:`FILE_KIND`.
    """

    #: The name written into saved files: a file is loaded only by its own class.
    FILE_KIND: str = ""
    #: The parts of a call timed in :attr:`last_timings`.
    PARTS: tuple = ("reconstruction",)

    last_status: str = "ok"
    last_timings: dict = {}

    @abc.abstractmethod
    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (actuators,) for a detector frame (N, N)."""

    def phase(self, frame) -> np.ndarray:
        """The mirror phase [rad] of the reconstructed commands, on the sensor's grid."""
        return self.dm.phase(np.asarray(self.reconstruct(frame), dtype=self.dm.dtype))

    def reset(self) -> None:
        """Forget anything carried between frames (linear reconstructors carry nothing)."""

    @property
    def actuators(self) -> int:
        return self.dm.actuators

    # ---- persistence --------------------------------------------------------------------
    @abc.abstractmethod
    def _arrays(self) -> dict:
        """Everything needed to rebuild the reconstructor, as numpy arrays and scalars."""

    @classmethod
    @abc.abstractmethod
    def _from_arrays(cls, z: dict, sensor, dm) -> "Reconstructor":
        """The reconstructor rebuilt from :meth:`_arrays` on `sensor` and `dm`."""

    def save(self, path) -> None:
        """Write the calibrated reconstructor to an ``.npz`` file."""
        np.savez(path, format_version=FORMAT_VERSION, kind=self.FILE_KIND, N=self.sensor.N,
                 actuators=self.dm.actuators, **self._arrays())

    @classmethod
    def load(cls, path, sensor, dm) -> "Reconstructor":
        """A reconstructor saved by :meth:`save`, for the same sensor grid and mirror."""
        z = read_saved(path)
        check_saved(z, cls.FILE_KIND, sensor, dm, path)
        return cls._from_arrays(z, sensor, dm)


def read_saved(path) -> dict:
    """The arrays of a saved reconstructor (ValueError naming `path` if unreadable)."""
    try:
        with np.load(pathlib.Path(path), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"path: cannot read {str(path)!r} as a saved reconstructor: {e}") from None


def check_saved(z: dict, kind: str, sensor, dm, path) -> None:
    """ValueError unless `z` holds a reconstructor of `kind` for this sensor grid and mirror."""
    if int(z.get("format_version", -1)) != FORMAT_VERSION:
        raise ValueError(f"path: {str(path)!r} has format version {int(z.get('format_version', -1))}, "
                         f"expected {FORMAT_VERSION}")
    if str(z.get("kind", "")) != kind:
        raise ValueError(f"path: {str(path)!r} holds a {str(z.get('kind', ''))!r} reconstructor, "
                         f"expected {kind!r}")
    if int(z["N"]) != sensor.N or int(z["actuators"]) != dm.actuators:
        raise ValueError(f"path: saved for N={int(z['N'])} and {int(z['actuators'])} actuators; "
                         f"got N={sensor.N} and {dm.actuators}")
