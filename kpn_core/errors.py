"""One error path for the command lines (``kpn`` and ``sfm-labels``).

Every failure of a command ends the same way: one line on stderr, ``PROG: error:
MESSAGE``, naming the culprit (file, flag or field), and a non-zero exit status
(2 unless the command maps an exception type to another status). The traceback is
printed only with ``-v``. Ctrl-C ends with ``PROG: interrupted`` and status 130,
SIGTERM with ``PROG: terminated`` and 143; both unwind normally, so temporary
folders are removed and child processes killed on the way out. A loop that can
save its state (``kpn train``) first finishes its step: :func:`stop_between_steps`.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence

EXIT_ERROR = 2


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that cleanup runs as for Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


class StopRequest:
    """The first SIGINT or SIGTERM received inside :func:`stop_between_steps`, if any."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def raise_now(self) -> None:
        """End the command as the signal would have: Terminated (status 143) or KeyboardInterrupt (130)."""
        raise _stop_exception(self.signum)


def _stop_exception(signum: int | None) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


@contextlib.contextmanager
def stop_between_steps(announce: Callable[[str], None]) -> Iterator[StopRequest]:
    """Let a loop finish its step (and save) when asked to stop.

    Inside, the first SIGINT or SIGTERM only sets ``request.signum`` and calls
    ``announce`` with a line saying so; the loop checks ``request.requested`` after each
    step, saves, and calls ``request.raise_now()``. A second signal raises at once. The
    previous handlers come back on exit. Outside the main thread (where no handler can
    be set) signals act as they would without it.
    """
    request = StopRequest()

    def on_signal(signum, frame) -> None:
        if request.requested:  # the second one: stop now
            raise _stop_exception(signum)
        request.signum = signum
        name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
        announce(f"{name}: stopping after this step and saving a checkpoint (again to stop at once)")

    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    # A signal the process was started ignoring (SIGINT of a background job) stays ignored.
    stops = [s for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) != signal.SIG_IGN]
    old = {s: signal.signal(s, on_signal) for s in stops}
    try:
        yield request
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def ignore_stop_signals(worker_id: int | None = None) -> None:
    """In a helper process (a DataLoader worker): leave SIGINT and SIGTERM to the main process.

    Ctrl-C reaches the whole process group, and a batch system's SIGTERM often does; a
    worker that died of it would fail the main process's step before it could save.
    The workers still end with the main process (DataLoader shuts them down).
    """
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def one_line(e: BaseException) -> str:
    """A one-line description of an exception that names what failed."""
    if isinstance(e, OSError) and e.strerror:
        where = e.filename if e.filename is not None else ""
        if e.filename2 is not None:
            where = f"{where} -> {e.filename2}"
        return f"{where}: {e.strerror}" if where else e.strerror
    if isinstance(e, MemoryError):
        return "out of memory (try a smaller size or batch)"
    raw = str(e)
    if "Original Traceback (most recent call last)" in raw:  # re-raised from a DataLoader worker
        raw = raw.strip().splitlines()[-1].partition(": ")[2] or raw
    text = " ".join(raw.split())
    if isinstance(e, ValueError | OSError) and text:  # the project's own errors: the message names the culprit
        return text
    name = type(e).__name__
    return f"{name}: {text}" if text else name


def run_command(
    prog: str,
    call: Callable[[], int | None],
    verbose: bool = False,
    exit_codes: Sequence[tuple[type[BaseException] | tuple[type[BaseException], ...], int]] = (),
) -> int:
    """Run a command's handler with the one error path.

    Args:
        prog: prefix of the messages, e.g. ``"kpn train"``.
        call: the handler; its return value is the exit status (None = 0).
        verbose: also print the traceback of a failure.
        exit_codes: (exception types, status) pairs checked in order before the
            default status 2.
    Returns:
        the exit status.
    """
    old = None
    with contextlib.suppress(ValueError):  # not the main thread: leave SIGTERM alone
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(call() or 0)
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if verbose:
            traceback.print_exc()
        mapped = [c for types, c in exit_codes if isinstance(e, types)]
        code = mapped[0] if mapped else EXIT_ERROR
        expected = bool(mapped) or isinstance(e, ValueError | OSError)
        message = " ".join(str(e).split()) if mapped and str(e) else one_line(e)
        hint = "" if verbose or expected else " (-v shows the traceback)"
        print(f"{prog}: error: {message}{hint}", file=sys.stderr)
        return code
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
