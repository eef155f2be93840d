"""fwfs_rt: real-time wavefront reconstruction for Fourier-type wavefront sensors.

The optics (the forward model ``I(phi) = sum_c w_c |F^-1(M_c . F(chi e^{-i phi}))|^2``,
its derivative and adjoint) run in the C++ core ``fwfs_rt._core``; this package adds
the mask catalogue (:mod:`fwfs_rt.masks`), validation, the command line and figures.
"""

from . import masks
from .masks import MaskSet
from .mirror import FriedDM
from .nope import Nope, NopeResult
from .pupil import disc_pupil
from .reconstructors import MVM, NopeReconstructor, PCuReD
from .sensor import Sensor, SensorImages

__version__ = "0.1.0"

__all__ = ["Sensor", "SensorImages", "MaskSet", "Nope", "NopeResult", "FriedDM", "MVM", "PCuReD", "NopeReconstructor", "disc_pupil", "masks", "__version__"]
