"""Worker processes end with their parent.

A worker pool's processes (joblib's loky) outlive a parent killed with ``kill -9``, each
holding its model and buffers. :func:`exit_with_parent`, called at the start of a worker's
task, starts (once per process) a daemon thread that ends the process when its parent is
gone: the parent process id changes when the parent dies and the worker is re-parented.
Polling is used rather than ``PR_SET_PDEATHSIG``, which fires when the parent *thread* that
started the worker ends, and a pool's managing thread may end while the pool lives on.
"""

from __future__ import annotations

import os
import threading
import time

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
