"""Writing files safely: atomic replacement and the permissions a plain ``open`` would give.

Every file the project writes (model files, run state, reports, pictures, SfM
reports, the ament index entries) goes through :func:`atomic_write`: the content is
written to a uniquely named temporary file next to the destination and renamed over
it, so a reader never sees a half-written file and two concurrent writers never
share a temporary file. No third-party imports: ``kpn_ros.ament`` runs before
anything heavy is installed.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import math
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


def paths_overlap(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` are the same path or one lies inside the other (symlinks resolved)."""
    ra, rb = Path(os.path.realpath(a)), Path(os.path.realpath(b))
    return ra == rb or ra.is_relative_to(rb) or rb.is_relative_to(ra)


def refuse_other_files(folder: str | os.PathLike, expected, requirement: str) -> list[str]:
    """Refuse a folder holding entries other than ``expected`` (hidden ones aside).

    Returns:
        the sorted names of the entries it holds (all expected); [] for a missing folder.
    Raises:
        FileExistsError: ``FOLDER is a folder of other files (a, b, c, ...); REQUIREMENT``.
    """
    folder = Path(folder)
    names = sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) if folder.is_dir() else []
    foreign = [n for n in names if n not in expected]
    if foreign:
        more = ", ..." if len(foreign) > 3 else ""
        raise FileExistsError(f"{folder} is a folder of other files ({', '.join(foreign[:3])}{more}); {requirement}")
    return names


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


def json_safe(data: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """``data`` with every non-finite float (NaN, infinity) replaced by None.

    Strict JSON has no NaN or Infinity (``json.dumps`` would write bare ``NaN``,
    which other parsers reject), and an undefined figure (a mean over nothing, an
    error without points) is honestly *null*. Objects with ``tolist`` (numpy arrays
    and scalars) and those ``default`` converts are converted first.
    """
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: json_safe(v, default) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [json_safe(v, default) for v in data]
    if data is None or isinstance(data, str | int | bool):
        return data
    if hasattr(data, "tolist"):
        return json_safe(data.tolist(), default)
    if default is not None:
        return json_safe(default(data), None)
    return data


def json_text(data: Any, default: Callable[[Any], Any] | None = None, indent: int | None = 2) -> str:
    """Strict JSON text of ``data`` with non-finite numbers as null (see :func:`json_safe`)."""
    return json.dumps(json_safe(data, default), indent=indent, allow_nan=False) + "\n"


def write_json(
    path: str | os.PathLike, data: Any, default: Callable[[Any], Any] | None = None, nonfinite: str = "raise"
) -> Path:
    """Write ``data`` as indented strict JSON (no NaN or Infinity) atomically.

    Args:
        nonfinite: ``"raise"``: a non-finite number is a ValueError naming ``path``
            (nothing is written); ``"null"``: it is written as null (reports, where a
            figure can be undefined, e.g. the reprojection error of no points).
    """
    if nonfinite == "null":
        return write_text(path, json_text(data, default))
    try:
        text = json.dumps(data, indent=2, allow_nan=False, default=default) + "\n"
    except ValueError as e:
        raise ValueError(f"{path}: refusing to write a non-finite number as JSON ({e})") from None
    return write_text(path, text)


def rename_noreplace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Rename ``src`` to ``dst`` only if nothing is at ``dst``, atomically where the OS can.

    Plain ``os.rename`` of a directory silently replaces an empty directory at ``dst``.
    On Linux this uses ``renameat2(RENAME_NOREPLACE)``; elsewhere (or on a file system
    without it) a check just before the rename.

    Raises:
        FileExistsError: something is at ``dst``.
    """
    src_b, dst_b = os.fsencode(src), os.fsencode(dst)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is not None:
        at_fdcwd, rename_noreplace_flag = -100, 1
        if renameat2(at_fdcwd, src_b, at_fdcwd, dst_b, rename_noreplace_flag) == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            raise FileExistsError(err, os.strerror(err), os.fsdecode(dst_b))
        if err not in (errno.ENOSYS, errno.EINVAL, errno.EPERM):
            raise OSError(err, os.strerror(err), os.fsdecode(dst_b))
    if os.path.lexists(dst):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), os.fsdecode(dst_b))
    os.rename(src, dst)


class OutputLock:
    """An exclusive claim on an output path: ``.<name>.kpn-lock`` next to it, ``flock``-ed.

    The lock is released when the process ends however it ends (the kernel drops
    ``flock`` locks), so a killed writer never blocks the next one. A second writer
    gets a FileExistsError naming the holder's PID.
    """

    def __init__(self, out: str | os.PathLike, what: str = "output", suffix: str = "kpn-lock"):
        self.out = Path(out)
        self.path = self.out.with_name(f".{self.out.name}.{suffix}")
        self.fd: int | None = None
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, umask_mode(0o666))
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise FileExistsError(
                    f"{self.out}: another kpn process (PID {holder}) is writing this {what}; "
                    f"wait for it or choose another path"
                ) from None
            try:  # the holder may have removed the file just before we locked it: lock the one that is there
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                self.fd = fd
                return
            os.close(fd)
        raise FileExistsError(f"{self.out}: could not lock {self.path}")

    def release(self) -> None:
        if self.fd is not None:
            try:
                self.path.unlink(missing_ok=True)
            finally:
                os.close(self.fd)
                self.fd = None
