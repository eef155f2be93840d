"""fwfs_rt: real-time wavefront reconstruction for Fourier-type wavefront sensors.

The optics (the forward model ``I(phi) = sum_c w_c |F^-1(M_c . F(chi e^{-i phi}))|^2``,
its derivative and adjoint) run in the C++ core ``fwfs_rt._core``; this package adds
the mask catalogue (:mod:`fwfs_rt.masks`), the reconstructors
(:mod:`fwfs_rt.reconstructors`), validation, and, as extras, the simulator
(:mod:`fwfs_rt.sim`), the command line, figures and the Taichi prototype.
The core imports and runs with numpy and scipy alone.
"""

from . import masks
from .masks import MaskSet
from .mirror import FriedDM
from .nope import Nope, NopeResult
from .pipeline import Pipeline, PipelineResult
from .pupil import disc_pupil
from . import reconstructors
from .reconstructors import MVM, NopeReconstructor, OversampledNope, PCuReD, Reconstructor
from .sensor import Sensor, SensorImages

__version__ = "0.1.0"

__all__ = ["Sensor", "SensorImages", "MaskSet", "Nope", "NopeResult", "FriedDM", "Reconstructor", "MVM",
           "PCuReD", "NopeReconstructor", "OversampledNope", "Pipeline", "PipelineResult", "disc_pupil",
           "masks", "reconstructors",
           "__version__"]
