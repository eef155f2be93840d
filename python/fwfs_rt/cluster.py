"""Where a sweep's work units run: in this process, on a local Dask cluster, or on an
existing Dask cluster (the ``cluster`` extra: ``dask[distributed]``).

Every sweep of the package (``fwfs-rt e2e``, ``fwfs-rt sd-factor``, ...) is a list of
independent work units, each a function of its task alone (one closed loop, one sensor's
measurement): :meth:`Sweep.map` runs them and returns their results **in task order**,
whatever ran where and in which order, so a sweep's table depends on its tasks and seeds
only. A work unit is a single-threaded loop: workers run one task per process at a time
(``threads_per_worker=1``) with the BLAS/OpenMP thread variables at 1 (a local cluster
sets them in its workers' environment; ``dask worker`` sets the same through its
``distributed.nanny.pre-spawn-environ`` defaults) and the sensors' FFTW plans made with
one thread (the package's default).

- ``Sweep(workers=1)``: in this process, one task after the other (no Dask needed).
- Every task runs with the BLAS/OpenMP thread pools limited to one thread
  (``threadpoolctl``, the ``sim`` extra), in this process and on a worker (on top of its
  environment, which a pool loaded earlier may not follow): a BLAS with other thread counts
  may round differently (measured: the SVD of the unseen-modes study at N = 128 on 2
  threads against 1; its null-space vectors then differ entirely).
- ``Sweep(workers=n)``: a ``distributed.LocalCluster`` of `n` worker processes, started
  here and closed with the sweep.
- ``Sweep(scheduler="tcp://host:8786")``: an existing cluster (started with ``dask
  scheduler`` and ``dask worker tcp://host:8786 --nthreads 1`` on other machines, each
  with this package installed); `scheduler` may also be a ``distributed.Client`` or a
  cluster object (``LocalCluster``), which the sweep uses and leaves open.

Progress: with ``progress=True`` a tqdm bar counts finished tasks (fed from Dask's
``as_completed``). A task that raises ends the sweep with its exception; the tasks not
yet run are cancelled.
"""

from __future__ import annotations

import functools
import logging

from ._extras import progress_bar, require

__all__ = ["Sweep", "THREAD_VARIABLES"]

#: Environment variables that make BLAS/OpenMP single-threaded in a worker process.
THREAD_VARIABLES = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _one_thread():
    """A context in which the BLAS/OpenMP pools loaded in this process run one thread."""
    return require("threadpoolctl", "sim", "a sweep's work unit").threadpool_limits(limits=1)


def _single_threaded(fn, task):
    """``fn(task)`` with the BLAS/OpenMP pools at one thread (on a worker: whatever the
    pools loaded there before, or the worker's environment, say)."""
    with _one_thread():
        return fn(task)


class Sweep:
    """Runs a sweep's work units (see the module docstring); a context manager.

    workers: processes of the local cluster (1: in this process), ignored with a
    `scheduler`. scheduler: an address (``"tcp://host:port"``), a ``distributed.Client``
    or a cluster object; None: a local cluster of `workers` (or this process).
    timeout: seconds to wait for the scheduler at an address."""

    def __init__(self, workers: int = 1, scheduler=None, timeout: float = 20.0):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
        if scheduler is not None and not (isinstance(scheduler, str) and scheduler.strip()) \
                and not hasattr(scheduler, "submit") and not hasattr(scheduler, "scheduler_address"):
            raise ValueError("scheduler: expected an address such as 'tcp://host:8786', a "
                             f"distributed.Client or a cluster object, got {scheduler!r}")
        self.workers = workers
        self._cluster = self._client = None
        self._own_client = self._own_cluster = False
        if scheduler is None and workers == 1:
            self.where = "this process"
            return
        require("distributed", "cluster", "running a sweep on a Dask cluster")
        from distributed import Client, LocalCluster

        if hasattr(scheduler, "submit"):                # a Client
            self._client = scheduler
        elif scheduler is not None:                     # an address or a cluster object
            try:
                self._client = Client(scheduler, timeout=timeout, set_as_default=False)
            except OSError as e:
                raise ValueError(f"scheduler: cannot connect to {scheduler!r}: {e}") from e
            self._own_client = True
        else:
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=":0", env=dict(THREAD_VARIABLES),
                                         silence_logs=logging.ERROR)
            self._own_cluster = True
            self._client = Client(self._cluster, set_as_default=False)
            self._own_client = True
        self.where = f"Dask scheduler {self._client.scheduler.address}"

    @property
    def client(self):
        """The ``distributed.Client`` (None in this process)."""
        return self._client

    def map(self, fn, tasks, progress: bool = False, label: str = "tasks", unit: str = "task") -> list:
        """``[fn(t) for t in tasks]``, run where the sweep runs; results in task order.
        `fn` must be importable by the workers (a module-level function of this package,
        or a ``functools.partial`` of one)."""
        tasks = list(tasks)
        if not tasks:
            return []
        bar = progress_bar(total=len(tasks), desc=label, unit=unit) if progress else None
        try:
            if self._client is None:
                # single-threaded here too: a BLAS with other thread counts sums in other
                # orders (an SVD's null-space vectors then differ entirely)
                out = []
                with _one_thread():
                    for t in tasks:
                        out.append(fn(t))
                        if bar is not None:
                            bar.update()
                return out
            from distributed import as_completed

            futures = self._client.map(functools.partial(_single_threaded, fn), tasks, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            out = [None] * len(tasks)
            try:
                for f in as_completed(futures, loop=self._client.loop):
                    out[index[f.key]] = f.result()      # raises the task's exception
                    if bar is not None:
                        bar.update()
            except BaseException:
                self._client.cancel(futures)
                raise
            return out
        finally:
            if bar is not None:
                bar.close()

    def close(self) -> None:
        """Close what the sweep opened (its client and local cluster)."""
        if self._own_client and self._client is not None:
            self._client.close()
        if self._own_cluster and self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None
        self._own_client = self._own_cluster = False

    def __enter__(self) -> "Sweep":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Sweep({self.where})"

