"""The validation simulator (docs/spec.md section 6), Python on top of the core (the ``sim``
extra: aotools, tqdm):

- :mod:`~fwfs_rt.sim.atmosphere`: von Karman phase screens and the multi-layer
  frozen-flow atmosphere;
- :mod:`~fwfs_rt.sim.truth`: the truth sensor (the optics on a finer grid, binned, with
  detector noise);
- :mod:`~fwfs_rt.sim.loop`: the closed loop (:class:`~fwfs_rt.sim.loop.LoopConfig`, the
  one table of its defaults; :class:`~fwfs_rt.sim.loop.LoopSystem`;
  :func:`~fwfs_rt.sim.loop.closed_loop`), with the loop's bookkeeping of warm restarts
  and timings;
- :mod:`~fwfs_rt.sim.e2e`: the paper's end-to-end experiment with its tuning procedure.
"""
