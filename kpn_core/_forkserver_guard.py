"""Imported only as a forkserver preload (``kpn_core.render_pool``): the forkserver dies with
the process that started it (:func:`kpn_core.procs.die_with_parent`).

Its import has that side effect on purpose; nothing else imports this module. The
render workers the forkserver forks call ``die_with_parent`` themselves (the kernel
clears the setting on fork), so a SIGKILLed ``kpn render --workers N`` takes the
forkserver and, through it, every worker with it.
"""
from __future__ import annotations

from .procs import die_with_parent

die_with_parent()
