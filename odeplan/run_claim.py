"""A run folder claimed by the process that trains in it, so that processes sharing one
output folder (``bench world-model`` with ``--train-seeds`` split between them, then a last
call with all of them to gather the scores) never train the same model twice.

The claim is a file, ``training.pid``, made atomically with the claimant's process id and
host. A process that finds a run claimed by another live process on this host waits until
that process has written the run's scores (then reads them instead of training) or has
died (then the claim is stale: it takes the run over and resumes from its checkpoint). A
claim left by a process killed outright is stale in the same way; one from another host
cannot be tested and is waited for, with its path in the message, so that a user can remove
it.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

CLAIM = "training.pid"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # no signal sent: only whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _holder(path: Path) -> tuple[int, str] | None:
    """(pid, host) of the claim at ``path``, or None when it is gone or unreadable."""
    try:
        pid, host = path.read_text().split(maxsplit=1)
        return int(pid), host.strip()
    except (FileNotFoundError, ValueError):
        return None


def _say(message: str) -> None:
    print(message, file=sys.stderr)


def claim(run: Path, done: Path, poll_s: float = 10.0, say: Callable[[str], None] = _say) -> bool:
    """Claim ``run`` for this process: True once claimed (train, then ``release``); False when
    another process finished it while this one waited (``done``, its scores, now exists)."""
    run.mkdir(parents=True, exist_ok=True)
    path, me, host = run / CLAIM, os.getpid(), socket.gethostname()
    told = False
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            holder = _holder(path)
            if holder is not None and holder[0] == me and holder[1] == host:
                return True  # ours already
            if holder is not None and holder[1] == host and not _alive(holder[0]):
                path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            if done.exists():
                return False
            if not told:
                who = "?" if holder is None else f"process {holder[0]} on {holder[1]}"
                say(f"{run.name}: being trained by {who}; waiting for its scores (claim: {path})")
                told = True
            time.sleep(poll_s)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{me} {host}\n")
        if done.exists():  # finished by another process just before this claim
            release(run)
            return False
        return True


def release(run: Path) -> None:
    """Give up this process's claim on ``run`` (after its scores are written, or on failure)."""
    path = run / CLAIM
    holder = _holder(path)
    if holder is not None and holder == (os.getpid(), socket.gethostname()):
        path.unlink(missing_ok=True)
