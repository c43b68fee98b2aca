"""Atomic file writes (a reader sees the old file or the new one, never half of one) and the
lock jobs hold around what they share.

Every checkpoint, manifest and result file of the package goes through these. Jobs that
start together (a grid's workers on one machine or on a cluster's shared file system) make
a shared file once: the first to take :func:`exclusive` makes it, the others wait and then
read it.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import warnings
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_save(obj, path: str | Path) -> None:
    """``torch.save`` to a temporary file, then an atomic rename."""
    import torch  # here: the lock below is also taken by processes that never load torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _tmp_name(path: Path) -> Path:
    # one per writer: two jobs writing the same file never share a half-written temporary
    return path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}.tmp")


class StaleLockWarning(UserWarning):
    """A job that held a shared lock ended without finishing what it held it for."""


@contextlib.contextmanager
def exclusive(path: str | Path, what: str, poll_s: float = 0.5):
    """Hold the lock file ``path`` while making ``what`` (waiting while another job holds it).

    The lock is the operating system's (``filelock.FileLock``: ``flock``, which Linux's NFS
    client maps to NFS locks), so a job that is killed, on any host, releases it with its
    process: nobody waits forever. The holder records itself in ``<path>.owner`` and removes
    the record when done; a record found on taking the lock is a holder that died midway,
    named in a :class:`StaleLockWarning` (what it left half-made was written atomically, so
    it is either absent or whole: the new holder checks and carries on).
    """
    from filelock import FileLock

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    owner = path.with_name(path.name + ".owner")
    lock = FileLock(str(path))
    waited = False
    while True:
        try:
            lock.acquire(timeout=poll_s)
            break
        except TimeoutError:
            if not waited:
                held = _read_owner(owner)
                print(f"waiting for {what}: {path} is held by "
                      f"{held.get('host', '?')} pid {held.get('pid', '?')}", flush=True)
                waited = True
    try:
        if owner.is_file():
            held = _read_owner(owner)
            warnings.warn(
                f"{path}: the job that held this lock for {what} ({held.get('host', '?')} pid "
                f"{held.get('pid', '?')}, since {held.get('since', '?')}) ended without finishing; "
                "taking it over", StaleLockWarning, stacklevel=3)
        atomic_write_text(owner, json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                             "since": time.strftime("%Y-%m-%d %H:%M:%S"), "what": what}))
        yield
        owner.unlink(missing_ok=True)
    finally:
        lock.release()


def _read_owner(owner: Path) -> dict:
    try:
        return json.loads(owner.read_text())
    except (OSError, ValueError):
        return {}
