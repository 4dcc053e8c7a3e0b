"""Logging set-up of the command-line tools: our packages' loggers, never the root logger.

Configuring the root logger (``logging.basicConfig``) would also print every library's
INFO records, such as PyOpenGL's note on each render. Library code only calls
``logging.getLogger(__name__)``; the entry points (``kpn``, ``sfm-labels``, the demo)
call :func:`configure` (errors go through kpn_core.errors).
"""

from __future__ import annotations

import logging
import sys

PACKAGES = ("kpn_core", "sfm_labels", "kpn_ros")
FORMAT = "%(levelname)s %(name)s: %(message)s"


class _Handler(logging.StreamHandler):
    """Ours, so that a second configure() (tests call main() repeatedly) replaces it.

    It writes to whatever ``sys.stderr`` is when a record comes, not to the stream of the
    moment it was made (which a caller that swapped stderr, such as pytest's capture, may
    have closed since).
    """

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ assigns it
        pass


def configure(level: int, fmt: str = FORMAT, packages: tuple[str, ...] = PACKAGES) -> None:
    """Send the records of ``packages`` at ``level`` and above to stderr (other loggers are left alone)."""
    handler = _Handler()
    handler.setFormatter(logging.Formatter(fmt))
    for name in packages:
        logger = logging.getLogger(name)
        logger.setLevel(level)
        for old in [h for h in logger.handlers if isinstance(h, _Handler)]:
            logger.removeHandler(old)
        logger.addHandler(handler)

