"""Former home of :func:`von_karman_phase`, now in :mod:`fwfs_rt.sim.atmosphere` (the one
atmosphere module); importing it from here still works and warns."""

import warnings

from .sim.atmosphere import von_karman_phase

warnings.warn("fwfs_rt.atmosphere is deprecated: import von_karman_phase from fwfs_rt.sim.atmosphere",
              DeprecationWarning, stacklevel=2)

__all__ = ["von_karman_phase"]
