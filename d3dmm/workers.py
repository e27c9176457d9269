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
