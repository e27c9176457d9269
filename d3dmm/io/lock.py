"""One run per output directory: an advisory lock on ``DIR/.lock``.

:func:`output_lock` takes ``fcntl.flock`` on ``DIR/.lock`` (making the directory), records
the holder's PID and command in it, and on exit releases it and removes the file; the kernel
releases it however the holder dies, even by ``kill -9``. A second run on the directory fails
at once with a ``ValueError`` naming the holder. A lock still held although its recorded
holder has ended (a child process that inherited it outlived its parent) is stale: the file
is replaced. While it holds the lock a run removes the partial files a killed run left
(:func:`d3dmm.io.fileio.remove_partial_files`): no other run can be writing them.
"""

from __future__ import annotations

import fcntl
import os
import time
from contextlib import contextmanager
from pathlib import Path

from d3dmm.io.fileio import remove_partial_files

LOCK_NAME = ".lock"
# A lock file found empty is being written by the run that just took it: retry this long.
_EMPTY_WAIT_S = 2.0


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _holder(fd):
    """``(pid, command)`` recorded in an open lock file, or None while it is empty."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 4096).decode("utf-8", "replace")
    if not text.endswith("\n"):  # empty, or being written
        return None
    pid, _, command = text.strip().partition(" ")
    return (int(pid), command) if pid.isdigit() else None


def _acquire(path, what):
    deadline = time.monotonic() + _EMPTY_WAIT_S
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder, inode = _holder(fd), os.fstat(fd).st_ino
            os.close(fd)
            if holder is None:
                if time.monotonic() > deadline:
                    raise ValueError(f"{path.parent}: in use by another run (its lock {path} names no holder); "
                                     "wait for it to end or use another --out") from None
                time.sleep(0.01)
                continue
            pid, command = holder
            if _alive(pid):
                raise ValueError(f"{path.parent}: in use by another run ({command or 'd3dmm'}, pid {pid}); wait for "
                                 "it to end or use another --out") from None
            try:  # stale: a new file, which the orphan does not hold (unless another run made it already)
                if os.stat(path).st_ino == inode:
                    os.unlink(path)
            except FileNotFoundError:
                pass
            continue
        # Another run may have removed or replaced the file between our open and flock.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {what}\n".encode())
        return fd


@contextmanager
def output_lock(folder, what="d3dmm", recursive=True):
    """Hold ``folder``'s lock for the body; one run per folder at a time.

    Parameters
    ----------
    folder : str or Path
        Made if missing (and removed again if the run leaves it empty).
    what : str
        The holder's command, named to a second run (e.g. ``"d3dmm synth"``).
    recursive : bool
        Remove a killed run's partial files in sub-folders too (else in ``folder`` only).

    Raises
    ------
    ValueError
        ``"{folder}: in use by another run ({what}, pid {pid}); wait for it to end or use
        another --out"``.
    """
    folder = Path(folder)
    made = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = _acquire(path, what)
    try:
        remove_partial_files(folder, recursive=recursive, lock_name=LOCK_NAME)
        yield path
    finally:
        try:  # removed while held, so no run takes a lock on a file about to go
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                os.unlink(path)
        except FileNotFoundError:
            pass
        os.close(fd)
        if made:  # a run refused before any work leaves no folder behind
            try:
                folder.rmdir()
            except OSError:  # not empty: it holds the run's outputs
                pass
