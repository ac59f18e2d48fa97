"""The compute backend of a run: this process, or a Dask distributed cluster.

`trainer.backend=local` (the default) fits every forest with scikit-learn's own joblib
threads (`learner.n_jobs`) and renders a dataset in this process (or `data.workers`
processes). `trainer.backend=dask` connects to a Dask cluster for the duration of the
fit: a `distributed.LocalCluster` of `trainer.n_workers` single-threaded worker processes
that the run starts and closes, or the running scheduler at `trainer.scheduler=ADDRESS`
(`tcp://host:8786`, see the README's "Scaling out"). Inside `compute_backend` the forests'
joblib parallelism goes to the cluster (joblib's own Dask backend: every tree is one task,
the feature matrix is scattered once per forest), and the dataset builder submits its
render batches there (`data.build.build(..., client=)`).

Why the bytes do not change: scikit-learn draws every tree's `random_state` in this
process before any tree is fitted, a tree is fitted by single-threaded C code that reads
the same float32 matrix whatever process it runs in, and the fitted trees come back in
the order they were submitted; render batches carry their own noise seed and are written
in submission order. Dask is an optional dependency (`pip install -e '.[cluster]'`);
without it everything but `backend=dask` works as before.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from typing import Any, Iterator, Optional, Tuple

__all__ = ["BACKENDS", "ClusterError", "ComputeBackend", "compute_backend", "dask_available", "require_dask"]

log = logging.getLogger("cascade_torch.cluster")

BACKENDS: Tuple[str, ...] = ("local", "dask")
INSTALL_HINT = "pip install -e '.[cluster]' (dask[distributed])"
# How long a run waits for the first worker of a remote scheduler before it gives up.
_WAIT_FOR_WORKERS_S = 60.0


class ClusterError(RuntimeError):
    """The Dask cluster cannot be used: dask missing, scheduler unreachable, no workers."""


@dataclass
class ComputeBackend:
    """What `compute_backend` yields.

    Attributes:
        kind: "local" or "dask".
        client: the `distributed.Client` of a Dask backend, None for local.
        n_workers: worker threads of the cluster (0 for local), the number of render
            batches worth keeping in flight.
    """

    kind: str
    client: Optional[Any] = None
    n_workers: int = 0


def dask_available() -> bool:
    """Whether `dask.distributed` can be imported (the `cluster` extra is installed)."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def require_dask() -> Any:
    """The `distributed` module, or `ClusterError` saying how to install it."""
    try:
        import distributed
    except ImportError as e:
        raise ClusterError(f"trainer.backend=dask needs Dask distributed, which is not installed: {INSTALL_HINT}"
                           ) from e
    return distributed


@contextlib.contextmanager
def compute_backend(kind: str, scheduler: Optional[str] = None, n_workers: int = 2) -> Iterator[ComputeBackend]:
    """Run the block on the backend `kind`; a Dask cluster it starts is closed on exit.

    Args:
        kind: "local" (nothing changes) or "dask".
        scheduler: address of a running Dask scheduler (e.g. "tcp://10.0.0.1:8786"); None
            starts a `LocalCluster` of `n_workers` processes with one thread each.
        n_workers: processes of that LocalCluster (ignored with `scheduler`).

    Yields:
        The `ComputeBackend`; with "dask", joblib's default backend inside the block is the
        cluster (`joblib.parallel_config(backend="dask")`), which scikit-learn's forests
        use for their tree fits.

    Raises:
        ClusterError: unknown kind, dask missing, scheduler unreachable or without workers.
    """
    if kind not in BACKENDS:
        raise ClusterError(f"trainer.backend: expected one of {list(BACKENDS)}, got {kind!r}")
    if kind == "local":
        yield ComputeBackend("local")
        return
    distributed = require_dask()
    import joblib

    with contextlib.ExitStack() as stack:
        if scheduler is None:
            # processes, not threads: scikit-learn's tree builder holds the GIL between
            # nodes, and render workers keep their own torch thread pools.
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=int(n_workers), threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.WARNING))
            client = stack.enter_context(distributed.Client(cluster, set_as_default=False))
            where = f"a local Dask cluster of {n_workers} worker processes"
        else:
            try:
                client = stack.enter_context(distributed.Client(str(scheduler), set_as_default=False,
                                                                timeout=_WAIT_FOR_WORKERS_S))
                client.wait_for_workers(1, timeout=_WAIT_FOR_WORKERS_S)
            except (OSError, TimeoutError) as e:
                raise ClusterError(f"trainer.scheduler: cannot use the Dask scheduler at {scheduler!r} "
                                   f"(no connection or no worker within {_WAIT_FOR_WORKERS_S:.0f} s): {e}") from e
            where = f"the Dask scheduler at {scheduler}"
        threads = sum(int(v) for v in client.nthreads().values())
        log.info("fitting on %s (%d worker threads)", where, threads)
        stack.enter_context(joblib.parallel_config(backend="dask", client=client))
        yield ComputeBackend("dask", client, threads)
