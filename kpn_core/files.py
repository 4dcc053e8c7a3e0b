"""Writing files safely: atomic replacement and the permissions a plain ``open`` would give.

Every file the project writes (model files, run state, reports, pictures, SfM
reports, the ament index entries) goes through :func:`atomic_write`: the content is
written to a uniquely named temporary file next to the destination and renamed over
it, so a reader never sees a half-written file and two concurrent writers never
share a temporary file. No third-party imports: ``kpn_ros.ament`` runs before
anything heavy is installed.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def current_umask() -> int:
    """The process umask, read without changing it.

    ``os.umask`` can only be read by setting it, which races with any other thread
    creating a file meanwhile. Linux (kernel 4.7+) reports it in the ``Umask:`` line
    of /proc/self/status. Elsewhere (macOS, old kernels) a probe file is created in
    the temporary directory with mode 0o777 and its permission bits say which the
    umask removed.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    probe_dir = tempfile.mkdtemp(prefix=".kpn-umask-")  # private (0700): nobody else creates files there
    probe = os.path.join(probe_dir, "probe")
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o777))
        return 0o777 & ~os.stat(probe).st_mode
    finally:
        Path(probe).unlink(missing_ok=True)
        os.rmdir(probe_dir)


def umask_mode(base: int = 0o666) -> int:
    """``base`` with the process umask applied: what a plain ``open``/``mkdir`` would create."""
    return base & ~current_umask()


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any], mode: int | None = None) -> Path:
    """Call ``write(tmp_path)`` and move the file it wrote to ``path`` atomically.

    The temporary file is unique (``mkstemp``) and keeps the destination's suffix,
    for writers that pick the format by extension (``cv2.imwrite``). It is removed
    if ``write`` fails or the process is interrupted.

    Args:
        path: destination; its folder is created.
        write: writes the content to the path it is given.
        mode: permission bits of the result; default: 0o666 less the umask (what
            ``open`` gives), not mkstemp's 0o600.
    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, umask_mode() if mode is None else mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | os.PathLike, text: str, mode: int | None = None) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), mode)


def write_bytes(path: str | os.PathLike, data: bytes, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), mode)


def write_json(path: str | os.PathLike, data: Any, default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``data`` as indented JSON (strict: no NaN or infinity) atomically."""
    return write_text(path, json.dumps(data, indent=2, allow_nan=False, default=default) + "\n")
