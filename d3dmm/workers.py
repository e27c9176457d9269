"""Worker processes: one set-up for every pool task, and ending with the parent.

A worker pool's processes (joblib's loky) outlive a parent killed with ``kill -9``, each
holding its model and buffers. :func:`exit_with_parent`, called at the start of a worker's
task, starts (once per process) a daemon thread that ends the process when its parent is
gone: the parent process id changes when the parent dies and the worker is re-parented.
Polling is used rather than ``PR_SET_PDEATHSIG``, which fires when the parent *thread* that
started the worker ends, and a pool's managing thread may end while the pool lives on.

:func:`worker_task` is the set-up every pooled task (``d3dmm synth``, ``d3dmm register``,
the cross-validation's folds) runs under.
"""

from __future__ import annotations

import os
import threading
import time
from contextlib import contextmanager, nullcontext

POLL_SECONDS = 0.5
_watching = None


def exit_with_parent():
    """Make this process exit (status 1) soon after its parent process dies. Idempotent."""
    global _watching
    if _watching == os.getpid():
        return
    _watching = os.getpid()
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(POLL_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="d3dmm-exit-with-parent", daemon=True).start()


@contextmanager
def worker_task(in_pool, one_blas_thread=None):
    """Run one task of a worker pool.

    In a pool's worker process the process ends with its parent (:func:`exit_with_parent`)
    and open3d's ray casting and the BLAS (``threadpoolctl``) take one thread each: the
    pool already splits the cores between its workers.

    Parameters
    ----------
    in_pool : bool
        The task runs in a pool's worker process (not in the calling process).
    one_blas_thread : bool, optional
        Limit the BLAS to one thread; default ``in_pool``. True keeps a matrix product's
        bits the same whatever the number of workers.
    """
    from threadpoolctl import threadpool_limits

    if in_pool:
        from d3dmm.render.renderer import set_raycast_threads

        exit_with_parent()
        set_raycast_threads(1)
    single = in_pool if one_blas_thread is None else one_blas_thread
    with threadpool_limits(limits=1) if single else nullcontext():
        yield


@contextmanager
def task_backend(scheduler=None, option="--scheduler"):
    """Where a batch's joblib tasks run: local worker processes, or the Dask cluster at ``scheduler``.

    Inside the context, ``joblib.Parallel(n_jobs=-1)`` runs its tasks on the cluster (every
    worker); without a scheduler nothing changes. The cluster's workers must see the same
    paths (a shared file system), as the tasks read and write files.

    Parameters
    ----------
    scheduler : str, optional
        A Dask scheduler's address (``tcp://host:8786``).
    option : str
        What the address was given as, for the error.

    Raises
    ------
    ValueError
        ``"--scheduler ADDRESS: no Dask scheduler answers there (...)"`` when it cannot be reached.
    """
    if scheduler is None:
        yield
        return
    from dask.distributed import Client
    from joblib import parallel_config

    try:
        client = Client(scheduler, timeout=CONNECT_SECONDS)
    except (OSError, TimeoutError) as e:
        raise ValueError(f"{option} {scheduler}: no Dask scheduler answers there ({e})") from None
    try:
        with parallel_config(backend="dask"):
            yield
    finally:
        client.close()


CONNECT_SECONDS = 10  # a cluster that does not answer in this long is taken for none
