"""Child processes that die with their parent, and one error path for the command lines.

:func:`die_with_parent` is called first thing in every child process the project
starts (COLMAP workers of ``sfm-labels``, render workers and their forkserver): on
Linux it asks the kernel to send SIGKILL when the parent dies (``PR_SET_PDEATHSIG``),
elsewhere a daemon thread watches the parent's PID. So a parent killed outright
(SIGKILL, out of memory) never leaves a worker running, holding a core and its
files, with parent 1.
"""
from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1


def _pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def die_with_parent(parent_pid: int | None = None, also_watch: int | None = None) -> None:
    """Make this process exit (SIGKILL) when its parent does.

    Args:
        parent_pid: the PID the parent had when it started us (e.g. passed in the
            environment); if the parent is already gone, or another process adopted us,
            this process exits at once. Default: the current parent.
        also_watch: another PID that must be alive now (checked once, against the race
            of a grandparent dying while we started), e.g. the main process of a render
            whose workers a forkserver started.
    """
    expected = os.getppid() if parent_pid is None else int(parent_pid)
    kernel = _pdeathsig(signal.SIGKILL)
    # The parent may have died between our fork and the prctl: then we were adopted.
    if os.getppid() != expected or (also_watch is not None and not _alive(also_watch)):
        os._exit(1)
    if kernel:
        return

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != expected:
                os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
