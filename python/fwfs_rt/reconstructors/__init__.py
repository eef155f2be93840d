"""Reconstructors: frame in, mirror commands out, one module per algorithm behind the
common interface of :class:`~fwfs_rt.reconstructors.base.Reconstructor` (calibrated
when made, ``reconstruct(frame)``, ``reset()``, ``save(path)`` / ``load(path, sensor,
dm)``):

- :class:`MVM` (``mvm.py``): the zonal matrix-vector multiplication;
- :class:`PCuReD` (``pcured.py``): preprocessed cumulative reconstruction, O(n_a);
- :class:`OGMVM` (``og.py``): the MVM with modal optical-gain compensation by probes;
- :class:`NopeReconstructor` (``nope.py``): NOPE seeded by either, with the regularised
  commands fit;
- :class:`OversampledNope` (``oversampled.py``): NOPE in command space on an oversampled
  model of the optics.
"""

from .base import Reconstructor
from .mvm import MVM, SIGNALS
from .nope import DEFAULT_ITERATIONS, DEFAULT_PRIOR, NopeReconstructor, laplacian_prior
from .og import OGMVM, ModalGainEstimator
from .oversampled import OversampledNope
from .pcured import PCuReD, derived_taps

__all__ = ["Reconstructor", "MVM", "OGMVM", "ModalGainEstimator", "PCuReD", "NopeReconstructor", "OversampledNope", "derived_taps",
           "laplacian_prior", "SIGNALS", "DEFAULT_PRIOR", "DEFAULT_ITERATIONS"]
