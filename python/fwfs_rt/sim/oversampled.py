"""Former home of :class:`OversampledNope`, now :mod:`fwfs_rt.reconstructors.oversampled`
(a reconstructor, not a part of the simulator); importing it from here still works and
warns."""

import warnings

from ..reconstructors.oversampled import OversampledNope

warnings.warn("fwfs_rt.sim.oversampled is deprecated: import OversampledNope from "
              "fwfs_rt.reconstructors (or fwfs_rt.reconstructors.oversampled)",
              DeprecationWarning, stacklevel=2)

__all__ = ["OversampledNope"]
