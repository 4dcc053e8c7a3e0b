"""The fault catalogue of issue 13: each case reproduces one way a careful user or an
attacker can feed a command something wrong, and judges what happened.

Used by tests/test_faults.py (every case must be a clean refusal) and by
benchmarks/faults.py (counts by class, for docs/reliability.md). A case is a function
``(tmp: Path) -> Outcome``; :func:`judge` classifies a run in this order:

* ``hang``: the command did not finish within its time limit;
* ``traceback``: an exception escaped, or a traceback reached stderr;
* ``data lost``: a user's file changed or vanished, or a child process outlived the
  command;
* ``outside access``: a file outside the given folders was opened (inotify watches a
  canary folder next to the data, so C-level reads by OpenCV count too);
* ``silent acceptance``: exit status 0 where a refusal was due;
* ``data lost`` also: something was left behind that must not be (an output of a
  refused run, a temporary folder, a lock);
* ``unclear refusal``: non-zero, but the message does not name the culprit;
* ``clean refusal``: the expected exit status and a message naming the culprit (or,
  for the cases where the right answer is to go on, e.g. skip-and-report, exactly
  that behaviour).

Datasets are tiny (16 px noise images, 32 px models): a case takes well under a
second in-process. Subprocesses are used only where a process is what is tested
(signals, orphans, a FIFO that could hang).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import io
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if "--tree" in sys.argv:  # benchmarks/faults.py --tree OLD: child processes import OLD's packages
    REPO = Path(sys.argv[sys.argv.index("--tree") + 1]).resolve()
CLASSES = ("clean refusal", "traceback", "silent acceptance", "hang", "data lost", "outside access", "unclear refusal")


# ----------------------------------------------------------------------------- observing a run


@dataclass
class Run:
    """What a command did: exit status (None: killed after its time limit), stdout, stderr."""

    code: int | None
    out: str = ""
    err: str = ""
    raised: str | None = None  # an exception that escaped an in-process call, formatted

    @property
    def last_line(self) -> str:
        lines = [ln for ln in self.err.strip().splitlines() if ln.strip()]
        return lines[-1] if lines else ""


@dataclass
class Outcome:
    klass: str
    detail: str = ""


def _in_process(main: Callable[[list[str]], int], argv: list[str]) -> Run:
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse: usage error, status 2
        code = e.code if isinstance(e.code, int) else 2
    except BaseException:  # noqa: BLE001 - anything escaping is the finding
        return Run(None, out.getvalue(), err.getvalue(), traceback.format_exc())
    return Run(code, out.getvalue(), err.getvalue())


def kpn(*argv) -> Run:
    """``kpn ARGV`` in this process."""
    from kpn_core.cli import main

    return _in_process(main, list(argv))


def sfm(*argv) -> Run:
    """``sfm-labels ARGV`` in this process."""
    from sfm_labels.cli import main

    return _in_process(main, list(argv))


def library(fn: Callable[[], object], *expected: type[BaseException]) -> Run:
    """A library call: status 2 when it raises one of ``expected`` (message in err), 0 when it returns."""
    try:
        fn()
    except expected as e:
        return Run(2, err=f"{type(e).__name__}: {e}")
    except BaseException:  # noqa: BLE001
        return Run(None, raised=traceback.format_exc())
    return Run(0)


def child_env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), PYOPENGL_PLATFORM="egl", OMP_NUM_THREADS="1")
    env.pop("PYTEST_CURRENT_TEST", None)
    return env


def _ppid_map() -> dict[int, int]:
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            out[int(d)] = int(stat.rpartition(")")[2].split()[1])
    return out


def descendants(pid: int) -> set[int]:
    """PIDs of every living process below ``pid``."""
    children: dict[int, list[int]] = {}
    for p, pp in _ppid_map().items():
        children.setdefault(pp, []).append(p)
    found, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in found:
                found.add(c)
                todo.append(c)
    return found


def alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped, does not count)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@dataclass
class Proc:
    """A command in a child process, with every descendant it started recorded."""

    argv: list[str]
    seen: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        self.p = subprocess.Popen(
            [sys.executable, *self.argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env(), text=True,
            cwd=REPO,
        )

    def poll_children(self) -> set[int]:
        self.seen |= descendants(self.p.pid)
        return self.seen

    def wait_for(self, cond: Callable[[], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.poll_children()
            if cond():
                return True
            if self.p.poll() is not None:
                return cond()
            time.sleep(0.02)
        return False

    def finish(self, timeout: float) -> Run:
        try:
            out, err = self.p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill_tree()
            out, err = self.p.communicate()
            return Run(None, out, err)
        return Run(self.p.returncode, out, err)

    def kill_tree(self) -> None:
        for pid in [self.p.pid, *self.poll_children()]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def survivors(self, grace: float = 10.0) -> list[str]:
        """Recorded descendants still running ``grace`` seconds after the command ended; they are then killed."""
        end = time.monotonic() + grace
        while time.monotonic() < end and any(alive(p) for p in self.seen):
            time.sleep(0.05)
        left = [f"{p} ({cmdline(p)[:60]})" for p in sorted(self.seen) if alive(p)]
        for p in self.seen:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        return left


def run_proc(argv: list[str], timeout: float) -> tuple[Run, list[str]]:
    """Run to the end (or ``timeout``); returns the run and surviving descendants."""
    pr = Proc(argv)
    pr.wait_for(lambda: False, 0.0)
    run = pr.finish(timeout)
    return run, pr.survivors(2.0)


class Snapshot:
    """Every file under a folder, with its bytes' digest and mode: the user's data, to compare afterwards."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.files = self._take()

    def _take(self) -> dict[str, tuple]:
        out = {}
        if not self.root.exists():
            return out
        for p in sorted(self.root.rglob("*")):
            rel = str(p.relative_to(self.root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_file():
                out[rel] = ("file", hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mode & 0o7777)
            elif p.is_dir():
                out[rel] = ("dir",)
        return out

    def changes(self) -> list[str]:
        now = self._take()
        diff = [f"{self.root / k}: {'changed' if k in now else 'gone'}" for k in self.files
                if now.get(k) != self.files[k]]
        diff += [f"{self.root / k}: added" for k in now if k not in self.files]
        return diff


class Canary:
    """A folder outside the given ones, watched with inotify: any open, read or write of
    a file in it (by this process, a child, or C code such as OpenCV) is recorded."""

    IN_ACCESS, IN_MODIFY, IN_OPEN, IN_CREATE, IN_DELETE, IN_MOVED_TO = 0x1, 0x2, 0x20, 0x100, 0x200, 0x80

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self._libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise OSError(ctypes.get_errno(), "inotify_init1")
        mask = self.IN_ACCESS | self.IN_MODIFY | self.IN_OPEN | self.IN_CREATE | self.IN_DELETE | self.IN_MOVED_TO
        if self._libc.inotify_add_watch(self.fd, os.fsencode(self.folder), mask) < 0:
            raise OSError(ctypes.get_errno(), "inotify_add_watch")

    def events(self) -> list[str]:
        """Names of the files touched since the watch began (directory listings excluded)."""
        names = []
        while True:
            try:
                buf = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            i = 0
            while i + 16 <= len(buf):
                _wd, mask, _cookie, n = struct.unpack_from("iIII", buf, i)
                name = buf[i + 16 : i + 16 + n].rstrip(b"\0").decode(errors="replace")
                if name:  # events on the folder itself (a listing) carry no name
                    names.append(name)
                i += 16 + n
        return names

    def close(self) -> None:
        os.close(self.fd)


def judge(
    run: Run,
    code: int | None,
    culprit: str | None,
    keep: list[Snapshot] = (),
    canaries: list[Canary] = (),
    absent: list[Path] = (),
    survivors: list[str] = (),
) -> Outcome:
    """Classify a run (see the module docstring).

    Args:
        code: the expected exit status (0 where going on is right).
        culprit: regex the message's last line must match (None: no check).
        keep: snapshots of user data that must be byte-identical.
        canaries: watched outside folders that must not be touched.
        absent: paths (globs allowed) that must not exist afterwards.
        survivors: descendant processes still alive after the command ended.
    """
    if run.code is None and run.raised is None:
        return Outcome("hang", run.last_line)
    if run.raised is not None or "Traceback (most recent call last)" in run.err:
        return Outcome("traceback", (run.raised or run.err).strip().splitlines()[-1])
    lost = [c for s in keep for c in s.changes()] + [f"process {s} outlived the command" for s in survivors]
    if lost:
        return Outcome("data lost", "; ".join(lost[:3]))
    touched = [f"{c.folder / n}" for c in canaries for n in c.events()]
    if touched:
        return Outcome("outside access", "; ".join(sorted(set(touched))[:3]))
    if code != 0 and run.code == 0:
        return Outcome("silent acceptance", run.out.strip()[-200:] or run.last_line)
    left = [f"{p}: left behind" for pattern in map(Path, absent) for p in pattern.parent.glob(pattern.name)]
    if left:
        return Outcome("data lost", "; ".join(left[:3]))
    if run.code != code:
        return Outcome("unclear refusal", f"exit {run.code}, expected {code}: {run.last_line}")
    if culprit is not None and not re.search(culprit, run.last_line):
        return Outcome("unclear refusal", f"message {run.last_line!r} does not match {culprit!r}")
    return Outcome("clean refusal", run.last_line)


# ----------------------------------------------------------------------------- builders


def _tests_on_path() -> None:
    """tests/ importable (helpers.py), once: the forkserver copies sys.path into every worker."""
    if str(REPO / "tests") not in sys.path:
        sys.path.insert(0, str(REPO / "tests"))


def tiny_dataset(root: Path, **kw) -> Path:
    _tests_on_path()
    from helpers import write_tiny_dataset

    return write_tiny_dataset(root, **kw)


def model_file(root: Path, nan: bool = False) -> Path:
    """A 32 px model file (an untrained network whose keypoints depend on the image)."""
    import torch

    _tests_on_path()
    from helpers import small_model

    from kpn_core.checkpoint import save_model

    model = small_model()
    if nan:
        with torch.no_grad():
            next(model.parameters()).fill_(float("nan"))
    return save_model(root / ("nan_model" if nan else "model"), model)


def png(path: Path, size=(64, 64), seed: int = 0) -> Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)
    return path


def truncated_jpeg(path: Path, size=(64, 64)) -> Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(1).integers(0, 255, (*size, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    path.write_bytes(buf.tobytes()[: len(buf) // 2])
    return path


def edit_views(root: Path, line: int, **changes) -> None:
    lines = (root / "views.jsonl").read_text().splitlines()
    rec = json.loads(lines[line - 1])
    rec.update(changes)
    lines[line - 1] = json.dumps(rec)
    (root / "views.jsonl").write_text("\n".join(lines) + "\n")


TRAIN = ["--size", "16", "--channels", "4", "--onet-channels", "4", "--dilations", "1,2", "--keypoints", "4",
         "--steps", "2", "--batch", "2", "--workers", "0", "--precision", "fp32", "--no-progress",
         "--log-every", "1", "--checkpoint-every", "1", "--val-every", "1", "--threads", "1"]


def train_args(data: Path, out: Path, *extra) -> list[str]:
    return ["train", "--data", data, "--out", out, *TRAIN, *extra]


META = {"image_size": [16, 16], "category": "test", "source": "render", "landmark_names": []}


# ----------------------------------------------------------------------------- the catalogue

CASES: list[tuple[int, str, Callable[[Path], Outcome]]] = []


def case(number: int, name: str):
    def register(fn):
        CASES.append((number, name, fn))
        return fn

    return register


# 1. inputs are read-only


@case(1, "sfm-labels --work P --images P/images (COLMAP's layout)")
def _(tmp):
    p = tmp / "P"
    for i in range(3):
        png(p / "images" / f"{i}.png", seed=i)
    keep = Snapshot(p)
    run = sfm("build", "--images", p / "images", "--work", p, "--out", tmp / "out")
    return judge(run, 2, r"--work .* overlaps --images", keep=[keep], absent=[tmp / "out"])


@case(1, "sfm-labels --out inside the image folder")
def _(tmp):
    p = tmp / "P"
    for i in range(3):
        png(p / "images" / f"{i}.jpg", seed=i)
    keep = Snapshot(p)
    run = sfm("build", "--images", p / "images", "--out", p / "images" / "labels")
    return judge(run, 2, r"--out .* overlaps --images", keep=[keep])


@case(1, "sfm-labels --report inside the image folder")
def _(tmp):
    p = tmp / "P"
    for i in range(3):
        png(p / "images" / f"{i}.png", seed=i)
    keep = Snapshot(p)
    run = sfm("build", "--images", p / "images", "--out", tmp / "out", "--report", p / "images" / "report.json")
    return judge(run, 2, r"--report .* overlaps --images", keep=[keep])


@case(1, "sfm-labels --work: a COLMAP project of the user's elsewhere")
def _(tmp):
    for i in range(3):
        png(tmp / "images" / f"{i}.png", seed=i)
    project = tmp / "project"
    (project / "sparse" / "0").mkdir(parents=True)
    (project / "database.db").write_bytes(b"SQLite format 3\0 the user's matches")
    (project / "sparse" / "0" / "cameras.bin").write_bytes(b"\x01\x02")
    keep = Snapshot(project)
    run = sfm("build", "--images", tmp / "images", "--work", project, "--out", tmp / "out")
    return judge(run, 2, r"--work .*project holds other files", keep=[keep], absent=[tmp / "out"])


@case(1, "sfm-labels --out is the masks folder")
def _(tmp):
    for i in range(3):
        png(tmp / "images" / f"{i}.png", seed=i)
        png(tmp / "masks" / f"{i}.png", seed=i)
    keep = Snapshot(tmp / "masks")
    run = sfm("build", "--images", tmp / "images", "--masks", tmp / "masks", "--out", tmp / "masks", "--force")
    return judge(run, 2, r"--out .* overlaps --masks", keep=[keep])


# 2. --out: races, --force, run directories


@case(2, "a folder appears at --out while the dataset is written")
def _(tmp):
    from kpn_core.dataset_writer import DatasetWriter

    out = tmp / "out"
    user = {}

    def write():
        with DatasetWriter(out, META) as w:
            tiny_dataset(tmp / "src")  # something to copy
            out.mkdir()
            (out / "notes.txt").write_text("the user's")
            user["snap"] = Snapshot(out)
            for line in (tmp / "src" / "views.jsonl").read_text().splitlines()[:2]:
                rec = json.loads(line)
                for key in ("image", "mask"):
                    w.path(rec[key]).write_bytes((tmp / "src" / rec[key]).read_bytes())
                rec.pop("landmarks")
                w.add_view(rec)

    run = library(write, FileExistsError)
    return judge(run, 2, r"appeared while the dataset was being written", keep=[user["snap"]],
                 absent=[tmp / ".kpn-tmp-out.*", tmp / ".out.kpn-lock"])


@case(2, "two renders into one --out")
def _(tmp):
    from kpn_core.dataset_writer import DatasetWriter

    out = tmp / "out"
    first = DatasetWriter(out, META)  # the first render, still writing
    try:
        run = kpn("render", "--category", "car", "--out", out, "--models", "1", "--pairs-per-model", "1",
                  "--size", "32", "--backgrounds", "none", "--no-progress")
        still_ours = first.tmp.is_dir()
    finally:
        first.abort()
    outcome = judge(run, 2, rf"another kpn process \(PID {os.getpid()}\) is writing", absent=[out])
    if outcome.klass == "clean refusal" and not still_ours:
        return Outcome("data lost", "the first writer's temporary folder was removed")
    return outcome


@case(2, "--force on a folder of the user's files")
def _(tmp):
    user = tmp / "photos"
    png(user / "a.png")
    (user / "notes.txt").write_text("keep me")
    keep = Snapshot(user)
    run = kpn("render", "--category", "car", "--out", user, "--force", "--models", "1", "--pairs-per-model", "1",
              "--size", "32", "--backgrounds", "none", "--no-progress")
    return judge(run, 2, r"is not a kpn dataset.*refusing to replace it", keep=[keep])


@case(2, "--force replaces a kpn dataset (the intended use)")
def _(tmp):
    ds = tiny_dataset(tmp / "ds")
    run = kpn("render", "--category", "car", "--out", ds, "--force", "--models", "1", "--pairs-per-model", "1",
              "--size", "32", "--backgrounds", "none", "--no-progress")
    outcome = judge(run, 0, None, absent=[tmp / ".kpn-tmp-ds.*", tmp / ".kpn-old-ds.*", tmp / ".ds.kpn-lock"])
    meta = json.loads((ds / "meta.json").read_text())
    if outcome.klass == "clean refusal" and meta["category"] != "car":
        return Outcome("silent acceptance", "the old dataset is still there")
    return outcome


@case(2, "kpn backgrounds fetch --force on a folder of the user's files")
def _(tmp):
    user = tmp / "photos"
    png(user / "a.png")
    (tmp / "debs").mkdir()
    keep = Snapshot(user)
    run = kpn("backgrounds", "fetch", "--out", user, "--force", "--debs", tmp / "debs", "--no-builtin")
    return judge(run, 2, r"is not a background pool .*refusing to replace it", keep=[keep])


@case(2, "kpn predict --json naming one of its input images")
def _(tmp):
    img = png(tmp / "a.png")
    keep = Snapshot(tmp)
    run = kpn("predict", img, "--ckpt", "unused", "--json", img)
    return judge(run, 2, r"--json would overwrite the input .*a\.png", keep=[keep])


@case(2, "two kpn train into one --out")
def _(tmp):
    from kpn_core.files import OutputLock

    data = tiny_dataset(tmp / "ds", landmarks=0)
    lock = OutputLock(tmp / "run", "training run")  # the first run, still training
    try:
        run = kpn(*train_args(data, tmp / "run"))
    finally:
        lock.release()
    return judge(run, 2, r"another kpn process .* is writing this training run", absent=[tmp / "run"])


@case(2, "kpn train --out a folder of the user's files")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    user = tmp / "docs"
    (user / "config.json").parent.mkdir()
    (user / "config.json").write_text('{"mine": true}')
    (user / "thesis.tex").write_text("\\begin{document}")
    keep = Snapshot(user)
    run = kpn(*train_args(data, user))
    return judge(run, 2, r"is a folder of other files", keep=[keep])


@case(2, "kpn eval --out a folder of the user's files (one named pairs.csv), even with --force")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    user = tmp / "docs"
    user.mkdir()
    (user / "pairs.csv").write_text("my,own,table\n")
    (user / "thesis.tex").write_text("\\begin{document}")
    keep = Snapshot(user)
    model = model_file(tmp)
    run = kpn("eval", "--ckpt", model, "--data", data, "--out", user, "--force", "--workers", "0", "--no-progress")
    return judge(run, 2, r"docs is a folder of other files \(thesis\.tex\)", keep=[keep])


@case(2, "kpn eval --out inside the dataset it evaluates")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    keep = Snapshot(data)
    model = model_file(tmp)
    run = kpn("eval", "--ckpt", model, "--data", data, "--out", data / "report", "--workers", "0", "--no-progress")
    return judge(run, 2, r"ds/report overlaps the dataset .*ds: inputs are only read", keep=[keep])


@case(2, "--resume on another category's data")
def _(tmp):
    a = tiny_dataset(tmp / "a", landmarks=0)
    b = tiny_dataset(tmp / "b", landmarks=0)
    meta = json.loads((b / "meta.json").read_text())
    meta["category"] = "chair"
    (b / "meta.json").write_text(json.dumps(meta))
    first = kpn(*train_args(a, tmp / "run", "--until-step", "1"))
    if first.code != 0:
        return judge(first, 0, None)
    keep = Snapshot(tmp / "run")
    run = kpn("train", "--data", b, "--out", tmp / "run", "--resume", "--no-progress", "--workers", "0",
              "--threads", "1")
    return judge(run, 2, r"trained on other data \(category 'test'\)", keep=[keep])


# 3. a full disk


@case(3, "disk full at commit: closing the record files fails")
def _(tmp):
    from kpn_core.dataset_writer import DatasetWriter

    def write():
        with DatasetWriter(tmp / "out", META) as w:
            w._views.close()
            w._views = open("/dev/full", "w")  # noqa: SIM115 - every flush fails with ENOSPC, as on a full disk
            w._views.write("x" * 100)

    run = library(write, OSError)
    return judge(run, 2, r"No space left on device",
                 absent=[tmp / "out", tmp / ".kpn-tmp-out.*", tmp / ".out.kpn-lock"])


@case(3, "disk full during a write, then an exception: abort must still clean up")
def _(tmp):
    from kpn_core.dataset_writer import DatasetWriter

    def write():
        with DatasetWriter(tmp / "out", META) as w:
            w._views.close()
            w._views = open("/dev/full", "w")  # noqa: SIM115
            w._views.write("x" * 100)
            raise OSError(28, "No space left on device", "images/0.png")

    run = library(write, OSError)
    return judge(run, 2, r"No space left on device",
                 absent=[tmp / "out", tmp / ".kpn-tmp-out.*", tmp / ".out.kpn-lock"])


# 4. datasets are confined to their folder


def _outside(tmp) -> tuple[Path, Canary]:
    outside = tmp / "outside"
    png(outside / "secret.png", size=(16, 16))
    return outside, Canary(outside)


@case(4, 'view "image": an absolute path outside the dataset (kpn train)')
def _(tmp):
    outside, canary = _outside(tmp)
    data = tiny_dataset(tmp / "ds", landmarks=0)
    edit_views(data, 2, image=str(outside / "secret.png"))
    run = kpn(*train_args(data, tmp / "run"))
    return judge(run, 2, r"views\.jsonl:2: image path .* is absolute", canaries=[canary], absent=[tmp / "run"])


@case(4, 'view "image": "../outside/secret.png" (kpn eval)')
def _(tmp):
    outside, canary = _outside(tmp)
    data = tiny_dataset(tmp / "ds", landmarks=0)
    edit_views(data, 3, image="../outside/secret.png")
    model = model_file(tmp)
    run = kpn("eval", "--ckpt", model, "--data", data, "--out", tmp / "report", "--workers", "0", "--no-progress")
    return judge(run, 2, r"views\.jsonl:3: image path .* resolves outside the dataset folder", canaries=[canary],
                 absent=[tmp / "report"])


@case(4, "a symlink in images/ leading out of the dataset (kpn eval)")
def _(tmp):
    outside, canary = _outside(tmp)
    data = tiny_dataset(tmp / "ds", landmarks=0)
    rec = json.loads((data / "views.jsonl").read_text().splitlines()[0])
    (data / rec["image"]).unlink()
    (data / rec["image"]).symlink_to(outside / "secret.png")
    model = model_file(tmp)
    run = kpn("eval", "--ckpt", model, "--data", data, "--out", tmp / "report", "--workers", "0", "--no-progress")
    return judge(run, 2, r"views\.jsonl:1: image path .* resolves outside", canaries=[canary],
                 absent=[tmp / "report"])


@case(4, 'mask: "/etc/passwd"')
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    edit_views(data, 1, mask="/etc/passwd")
    run = kpn(*train_args(data, tmp / "run"))
    return judge(run, 2, r"views\.jsonl:1: mask path '/etc/passwd' is absolute", absent=[tmp / "run"])


# 5. truncated files


@case(5, "kpn predict on a truncated JPEG")
def _(tmp):
    img = truncated_jpeg(tmp / "photo.jpg", size=(96, 128))
    model = model_file(tmp / "m")
    keep = Snapshot(tmp)
    run = kpn("predict", img, "--ckpt", model, "--json", tmp / "m" / "p.json")
    return judge(run, 2, r"photo\.jpg: truncated or corrupt JPEG", keep=[keep], absent=[tmp / "m" / "p.json"])


@case(5, "sfm-labels input with a truncated JPEG: skipped and reported")
def _(tmp):
    from sfm_labels.images import stage_images

    src = tmp / "images"
    for i in range(3):
        png(src / f"{i}.png", seed=i)
    truncated_jpeg(src / "3.jpg")
    keep = Snapshot(src)
    staged = {}
    run = library(lambda: staged.setdefault("s", stage_images(src, tmp / "work" / "images")), ValueError)
    outcome = judge(run, 0, None, keep=[keep])
    if outcome.klass != "clean refusal":
        return outcome
    s = staged["s"]
    skipped = {d["file"]: d["reason"] for d in s.skipped}
    if "3.jpg" not in skipped or "3.jpg" in {im.source for im in s.images}:
        return Outcome("silent acceptance", f"staged {s.names}, skipped {skipped}")
    return Outcome("clean refusal", f"skipped 3.jpg: {skipped['3.jpg']}")


# 6. every referenced file checked at load


@case(6, "two broken images in a dataset: both named at load, before training")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    recs = [json.loads(x) for x in (data / "views.jsonl").read_text().splitlines()]
    p1, p2 = data / recs[4]["image"], data / recs[9]["mask"]
    p1.write_bytes(p1.read_bytes()[:-30])  # truncated
    p2.write_bytes(b"GIF89a not a png")
    run = kpn(*train_args(data, tmp / "run"))
    outcome = judge(run, 2, r"2 bad image file\(s\).*views\.jsonl:5: image .*truncated"
                    r".*views\.jsonl:10: mask .*not a PNG")
    if outcome.klass == "clean refusal" and (tmp / "run" / "log.csv").exists():
        return Outcome("silent acceptance", "training started before the bad files were found")
    return outcome


@case(6, "an image whose body is corrupt (header and end intact), read by a data worker")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    rec = json.loads((data / "views.jsonl").read_text().splitlines()[0])
    path = data / rec["image"]
    b = bytearray(path.read_bytes())
    for i in range(40, len(b) - 20):
        b[i] ^= 0x55
    path.write_bytes(bytes(b))
    args = train_args(data, tmp / "run")
    args[args.index("--workers") + 1] = "1"
    run = kpn(*args)
    return judge(run, 2, r"o0v0\.png: not a readable image$")


@case(4, 'view "image": "" (the dataset folder itself)')
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    edit_views(data, 1, image="")
    return judge(kpn(*train_args(data, tmp / "run")), 2, r"views\.jsonl:1: image must be a non-empty relative path")


# 7. silent nonsense


@case(7, "meta.json image_size does not match the images")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    meta = json.loads((data / "meta.json").read_text())
    meta["image_size"] = [32, 32]
    (data / "meta.json").write_text(json.dumps(meta))
    return judge(kpn(*train_args(data, tmp / "run")), 2, r"is 16x16, but meta\.json image_size says 32x32")


@case(7, "one image of another size (its K would be mis-scaled)")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    rec = json.loads((data / "views.jsonl").read_text().splitlines()[6])
    png(data / rec["image"], size=(24, 24))
    return judge(kpn(*train_args(data, tmp / "run")), 2, r"views\.jsonl:7: image .* is 24x24")


@case(7, "a pair with a == b")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    with (data / "pairs.jsonl").open("a") as f:
        f.write(json.dumps({"a": "o0v1", "b": "o0v1"}) + "\n")
    return judge(kpn(*train_args(data, tmp / "run")), 2, r"pairs\.jsonl:\d+: pair of view 'o0v1' with itself")


@case(7, "kpn train --noise nan")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--noise", "nan")), 2, r"loss\.pose_noise must be finite")


@case(7, "kpn train --loss-pose -1")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--loss-pose", "-1")), 2, r"loss\.pose must be non-negative")


@case(7, "kpn train --until-step 0")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    run = kpn(*train_args(data, tmp / "run", "--until-step", "0"))
    return judge(run, 2, r"until_step must be at least 1", absent=[tmp / "run"])


@case(7, "sfm-labels --margin 1e6")
def _(tmp):
    for i in range(3):
        png(tmp / "images" / f"{i}.png", seed=i)
    run = sfm("build", "--images", tmp / "images", "--out", tmp / "out", "--margin", "1e6")
    return judge(run, 2, r"--margin must be in \[0, 3\]", absent=[tmp / "out"])


@case(7, "kpn predict on a 1x1 image")
def _(tmp):
    img = png(tmp / "dot.png", size=(1, 1))
    run = kpn("predict", img, "--ckpt", model_file(tmp), "--json", tmp / "p.json")
    return judge(run, 2, r"1x1 image is too small", absent=[tmp / "p.json"])


@case(7, "kpn render --backgrounds: a folder of unreadable files")
def _(tmp):
    bg = tmp / "bg"
    bg.mkdir()
    for i in range(3):
        (bg / f"{i}.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    truncated_jpeg(bg / "3.jpg")
    run = kpn("render", "--category", "car", "--out", tmp / "out", "--models", "1", "--pairs-per-model", "1",
              "--size", "32", "--backgrounds", bg, "--no-progress")
    return judge(run, 2, r"--backgrounds .*: none of its 4 image file\(s\) can be read", absent=[tmp / "out"])


@case(7, "kpn predict with a model of NaN weights")
def _(tmp):
    img = png(tmp / "a.png")
    run = kpn("predict", img, "--ckpt", model_file(tmp, nan=True), "--json", tmp / "p.json")
    return judge(run, 2, r"nan_model\.safetensors: tensor .* holds non-finite values", absent=[tmp / "p.json"])


@case(7, "non-finite figures in an sfm-labels report: strict JSON (null)")
def _(tmp):
    from sfm_labels.export import write_json

    path = tmp / "report.json"
    run = library(lambda: write_json(path, {"error": float("inf"), "arr": np.array([1.0, np.nan])}), ValueError)
    if run.code != 0:
        return judge(run, 0, None)

    def strict(text):
        return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"bare {c}")))

    try:
        doc = strict(path.read_text())
    except ValueError as e:
        return Outcome("silent acceptance", f"invalid JSON written: {e}")
    if doc != {"error": None, "arr": [1.0, None]}:
        return Outcome("silent acceptance", f"wrote {doc}")
    return Outcome("clean refusal", "non-finite numbers written as null")


# 8. one error path: a line, exit 2, no traceback


@case(8, "--out under a regular file (NotADirectoryError)")
def _(tmp):
    (tmp / "file.txt").write_text("x")
    keep = Snapshot(tmp)
    run = kpn("render", "--category", "car", "--out", tmp / "file.txt" / "ds", "--models", "1",
              "--pairs-per-model", "1", "--size", "32", "--backgrounds", "none", "--no-progress")
    return judge(run, 2, r"file\.txt: (Not a directory|File exists)", keep=[keep])


@case(8, "kpn predict --json into a missing folder under a file")
def _(tmp):
    (tmp / "file.txt").write_text("x")
    img = png(tmp / "a.png")
    run = kpn("predict", img, "--ckpt", model_file(tmp), "--json", tmp / "file.txt" / "p.json")
    return judge(run, 2, r"file\.txt: (Not a directory|File exists)")


@case(8, "kpn train --size 0")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--size", "0")), 2, r"model\.image_size must be in \[16, 1024\]")


@case(8, "kpn train --size 100000 (would allocate tens of GB)")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--size", "100000")), 2, r"model\.image_size must be in")


@case(8, "kpn train --lr inf")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--lr", "inf")), 2, r"lr must be finite")


@case(8, "kpn train --channels 0")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    return judge(kpn(*train_args(data, tmp / "run", "--channels", "0")), 2, r"model\.channels must be in \[1, 1024\]")


@case(8, "kpn predict --crop 0 0 100000 100000 (a 30 GB padded copy)")
def _(tmp):
    img = png(tmp / "a.png")
    run = kpn("predict", img, "--ckpt", model_file(tmp), "--crop", "0", "0", "100000", "100000")
    return judge(run, 2, r"crop 100000x100000 is more than 4 times the 64x64 image")


@case(8, "kpn predict --device cuda without a GPU")
def _(tmp):
    import torch

    img = png(tmp / "a.png")
    run = kpn("predict", img, "--ckpt", model_file(tmp), "--device", "cuda")
    if torch.cuda.is_available():
        return judge(run, 0, None)
    return judge(run, 2, r"device 'cuda' requested, but PyTorch sees no CUDA GPU")


@case(8, "kpn eval --device cuda without a GPU")
def _(tmp):
    import torch

    data = tiny_dataset(tmp / "ds", landmarks=0)
    run = kpn("eval", "--ckpt", model_file(tmp), "--data", data, "--out", tmp / "rep", "--device", "cuda",
              "--workers", "0", "--no-progress")
    if torch.cuda.is_available():
        return judge(run, 0, None)
    return judge(run, 2, r"PyTorch sees no CUDA GPU", absent=[tmp / "rep"])


def _header_model(tmp: Path, **changes) -> Path:
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    src = model_file(tmp)
    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
    cfg = json.loads(meta["kpn_model_config"])
    cfg.update(changes)
    meta["kpn_model_config"] = json.dumps(cfg)
    dst = tmp / "edited.safetensors"
    save_file(load_file(str(src)), str(dst), metadata=meta)
    return dst


@case(8, "model header: image_size is a string")
def _(tmp):
    run = kpn("predict", png(tmp / "a.png"), "--ckpt", _header_model(tmp, image_size="32"))
    return judge(run, 2, r"edited\.safetensors: model configuration in the header: image_size must be an integer")


@case(8, "model header: image_size <= 0")
def _(tmp):
    run = kpn("predict", png(tmp / "a.png"), "--ckpt", _header_model(tmp, image_size=-4))
    return judge(run, 2, r"edited\.safetensors: model configuration in the header: image_size must be in")


@case(8, "traceback only with -v")
def _(tmp):
    quiet = kpn("predict", tmp / "missing.png", "--ckpt", "x")
    loud = kpn("-v", "predict", tmp / "missing.png", "--ckpt", "x")
    outcome = judge(quiet, 2, r"missing\.png: no such file")
    if outcome.klass != "clean refusal":
        return outcome
    if "Traceback (most recent call last)" not in loud.err or loud.code != 2:
        return Outcome("unclear refusal", f"-v gave no traceback (exit {loud.code})")
    return outcome


# 9. no hangs


@case(9, "kpn predict on a FIFO named x.png")
def _(tmp):
    fifo = tmp / "x.png"
    os.mkfifo(fifo)
    model = model_file(tmp)
    run, left = run_proc(["-m", "kpn_core.cli", "predict", str(fifo), "--ckpt", str(model)], timeout=120)
    return judge(run, 2, r"x\.png: not a regular file", survivors=left)


@case(9, "a FIFO as a dataset image (kpn train)")
def _(tmp):
    data = tiny_dataset(tmp / "ds", landmarks=0)
    rec = json.loads((data / "views.jsonl").read_text().splitlines()[1])
    (data / rec["image"]).unlink()
    os.mkfifo(data / rec["image"])
    run, left = run_proc(["-m", "kpn_core.cli", *map(str, train_args(data, tmp / "run"))], timeout=120)
    return judge(run, 2, r"views\.jsonl:2: image file .*o0v1\.png is not a regular file", survivors=left)


@case(2, "sfm-labels --video that does not exist")
def _(tmp):
    run = sfm("build", "--video", tmp / "missing.mp4", "--images", tmp / "frames", "--out", tmp / "out")
    return judge(run, 2, r"--video .*missing\.mp4: no such video file", absent=[tmp / "out", tmp / "frames"])


# 10. no orphans, no workspaces left


@case(10, "SIGKILL of kpn render --workers 2")
def _(tmp):
    out = tmp / "out"
    pr = Proc(["-m", "kpn_core.cli", "render", "--category", "car", "--out", str(out), "--models", "40",
               "--pairs-per-model", "4", "--size", "48", "--workers", "2", "--backgrounds", "none", "--no-progress"])
    started = pr.wait_for(lambda: any(tmp.glob(".kpn-tmp-out*/images/*/v001.png")), timeout=180)
    if not started:
        pr.kill_tree()
        run = pr.finish(5)
        return judge(run if run.code is not None else Run(None, err="the render never started"), 0, None)
    workers = {p for p in pr.seen if alive(p)}
    os.kill(pr.p.pid, signal.SIGKILL)
    pr.finish(30)
    left = pr.survivors(3.0)  # dying with the parent is immediate; an orphan may finish its job later
    if len(workers) < 3:  # forkserver + 2 workers (+ their resource tracker)
        return Outcome("unclear refusal", f"only {len(workers)} child processes were seen")
    # the next writer of the same --out removes what the killed one left
    again = kpn("render", "--category", "car", "--out", out, "--models", "1", "--pairs-per-model", "1",
                "--size", "32", "--backgrounds", "none", "--no-progress")
    return judge(again, 0, None, survivors=left, absent=[tmp / ".kpn-tmp-out.*", tmp / ".out.kpn-lock"])


_SEQUENCE: list[Path] = []


def _sequence(tmp: Path) -> Path:
    """pycolmap's synthetic images (made once per process, copied per case)."""
    import tempfile

    from sfm_labels import synthetic

    if not _SEQUENCE:
        cache = Path(tempfile.mkdtemp(prefix="kpn-faults-seq-")) / "images"
        atexit.register(shutil.rmtree, cache.parent, True)
        synthetic.colmap_sequence(cache, num_frames=8, width=480, height=360)
        _SEQUENCE.append(cache)
    shutil.copytree(_SEQUENCE[0], tmp / "images")
    return tmp / "images"


def _sfm_signal(tmp: Path, sig: int) -> tuple[Run, list[str], list[Path], Snapshot]:
    images = _sequence(tmp)
    keep = Snapshot(images)
    out = tmp / "out"
    pr = Proc(["-m", "sfm_labels.cli", "build", "--images", str(images), "--out", str(out), "--threads", "1",
               "--size", "32"])
    worker = pr.wait_for(lambda: any("sfm_labels.worker" in cmdline(p) for p in pr.seen if alive(p)), timeout=120)
    if not worker:
        pr.kill_tree()
        return pr.finish(5), pr.survivors(1.0), [], keep
    time.sleep(0.3)
    # the workspace: next to --out (or, before issue 13, wherever the worker's spec file lies)
    workspaces = list(tmp.glob(".sfm-labels-work-out.*")) or [
        Path(a).parent for p in pr.seen for a in cmdline(p).split() if a.endswith(".json") and "sfm-labels" in a
    ][:1]
    os.kill(pr.p.pid, sig)
    run = pr.finish(60)
    return run, pr.survivors(3.0), workspaces, keep  # children die at once with the parent


@case(10, "SIGTERM of sfm-labels during COLMAP")
def _(tmp):
    run, left, workspaces, keep = _sfm_signal(tmp, signal.SIGTERM)
    if not workspaces and not left:
        return Outcome("unclear refusal", f"no workspace was seen while COLMAP ran (exit {run.code})")
    return judge(run, 143, r"sfm-labels: terminated", keep=[keep], survivors=left,
                 absent=[*workspaces, tmp / ".sfm-labels-work-out.*", tmp / "out", tmp / ".out.sfm-lock"])


@case(10, "Ctrl-C (SIGINT) of sfm-labels during COLMAP")
def _(tmp):
    run, left, workspaces, keep = _sfm_signal(tmp, signal.SIGINT)
    return judge(run, 130, r"sfm-labels: interrupted", keep=[keep], survivors=left,
                 absent=[*workspaces, tmp / ".sfm-labels-work-out.*", tmp / "out"])


@case(10, "SIGKILL of sfm-labels during COLMAP; the next run removes the workspace")
def _(tmp):
    run, left, workspaces, keep = _sfm_signal(tmp, signal.SIGKILL)
    if run.code != -signal.SIGKILL or left:
        return judge(run, -9, None, survivors=left)
    if not workspaces:
        return Outcome("unclear refusal", "no workspace was seen while COLMAP ran")
    # a refused next run (bad --margin is checked before any work) must not touch it; a real one removes it
    nxt = sfm("build", "--images", tmp / "images", "--out", tmp / "out", "--threads", "1", "--size", "32",
              "--timeout", "0.01")
    return judge(nxt, 4, r"COLMAP features did not finish within 0\.01 s", keep=[keep], survivors=left,
                 absent=[*workspaces, tmp / "out"])


def run_case(fn: Callable[[Path], Outcome], tmp: Path) -> Outcome:
    """Run one case in a fresh folder; an exception of the harness itself counts as a traceback."""
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        return fn(tmp)
    except (ImportError, AttributeError) as e:  # run against an older tree without the API a case needs
        return Outcome("not applicable", f"{type(e).__name__}: {e}")
    except BaseException as e:  # noqa: BLE001
        if isinstance(e, KeyboardInterrupt):
            raise
        return Outcome("traceback", f"in the case itself: {type(e).__name__}: {e}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
