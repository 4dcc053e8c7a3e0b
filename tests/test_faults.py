"""Issue 13's fault catalogue (tests/fault_cases.py): every case must be a clean refusal.

Each case reproduces one fault (a user's folder as --out, a path out of the dataset, a
truncated JPEG, NaN weights, a FIFO, SIGKILL of a render with workers, ...) and judges
the run: the expected exit status, a message naming the culprit, the user's files
byte-identical (sha256 and mode of every file), no process left (by PID), nothing
opened in a watched folder outside the given ones (inotify). benchmarks/faults.py runs
the same catalogue and counts the outcomes by class (docs/reliability.md).
"""

from __future__ import annotations

import pytest
from fault_cases import CASES, run_case


@pytest.mark.parametrize(("number", "name", "fn"), CASES, ids=[f"{n}-{name}" for n, name, _ in CASES])
def test_fault_is_refused_cleanly(number, name, fn, tmp_path):
    outcome = run_case(fn, tmp_path / "case")
    assert outcome.klass == "clean refusal", f"case {number} ({name}): {outcome.klass}: {outcome.detail}"


def test_judge_tells_the_classes_apart(tmp_path):
    """The classifier itself: a changed user file, a touched canary, exit 0, a vague message."""
    from fault_cases import Canary, Run, Snapshot, judge

    user = tmp_path / "user"
    user.mkdir()
    (user / "a.txt").write_text("original")
    snap = Snapshot(user)
    outside = Canary(tmp_path / "outside")
    (tmp_path / "outside" / "b.txt").write_text("x")  # written: must be seen
    refused = Run(2, err="kpn x: error: user/a.txt is bad\n")
    assert judge(refused, 2, r"a\.txt", canaries=[outside]).klass == "outside access"
    assert judge(refused, 2, r"a\.txt").klass == "clean refusal"
    assert judge(refused, 2, r"b\.txt").klass == "unclear refusal"
    assert judge(Run(0), 2, r"a\.txt").klass == "silent acceptance"
    assert judge(Run(None), 2, None).klass == "hang"
    assert judge(Run(2, err="Traceback (most recent call last):\n  boom\n"), 2, None).klass == "traceback"
    (user / "a.txt").write_text("overwritten")
    assert judge(refused, 2, r"a\.txt", keep=[snap]).klass == "data lost"
    outside.close()


def test_lock_of_a_killed_writer_does_not_block_the_next(tmp_path):
    """The output lock is a flock: held, it names the holder; its holder SIGKILLed, it is free at once."""
    import os
    import signal
    import subprocess
    import sys

    from fault_cases import child_env

    from kpn_core.files import OutputLock

    out = tmp_path / "out"
    code = f"from kpn_core.files import OutputLock; l = OutputLock({str(out)!r}); print('locked', flush=True); input()"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stdin=subprocess.PIPE,
                              env=child_env(), text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FileExistsError, match=rf"another kpn process \(PID {holder.pid}\)"):
            OutputLock(out)
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    lock = OutputLock(out)  # the stale lock file is still there, but nobody holds it
    lock.release()
    assert not (tmp_path / ".out.kpn-lock").exists()


def test_rename_noreplace_never_replaces_an_empty_folder(tmp_path):
    """os.rename would silently replace an empty directory; the commit's rename must not."""
    from kpn_core.files import rename_noreplace

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "f").write_text("new")
    (tmp_path / "dst").mkdir()
    with pytest.raises(FileExistsError):
        rename_noreplace(tmp_path / "src", tmp_path / "dst")
    assert (tmp_path / "src" / "f").is_file() and not any((tmp_path / "dst").iterdir())
    rename_noreplace(tmp_path / "src", tmp_path / "new")
    assert (tmp_path / "new" / "f").read_text() == "new"
