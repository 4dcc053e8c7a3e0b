"""Logging of the command-line tools: our loggers only (error lines: kpn_core.errors, tests/test_faults.py)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pytest

from kpn_core import logs


@pytest.mark.slow
def test_kpn_logs_its_own_records_and_not_other_libraries(tmp_path):
    """The root logger stays unconfigured: PyOpenGL's INFO line does not appear on every render."""
    cmd = [sys.executable, "-m", "kpn_core.cli", "render", "--category", "car", "--out", str(tmp_path / "ds"),
           "--models", "1", "--pairs-per-model", "1", "--size", "16", "--backgrounds", "none"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "TQDM_DISABLE": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "INFO kpn_core.render: wrote 2 views of 1 models" in proc.stderr
    assert "OpenGL" not in proc.stderr, proc.stderr


def test_configure_replaces_its_handler_and_leaves_the_root_logger():
    root_handlers = list(logging.getLogger().handlers)
    for level in (logging.DEBUG, logging.WARNING):
        logs.configure(level)
    ours = [h for h in logging.getLogger("kpn_core").handlers if isinstance(h, logs._Handler)]
    assert len(ours) == 1 and logging.getLogger("sfm_labels").level == logging.WARNING
    assert logging.getLogger().handlers == root_handlers

