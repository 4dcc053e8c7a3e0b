"""kpn_core.files: atomic writes with unique temporary names, permissions from the umask."""

from __future__ import annotations

import builtins
import json
import os
import stat
import threading
from pathlib import Path

import pytest

from kpn_core import files
from kpn_ros import ament


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_current_umask_reads_without_changing_it(umask_027):
    assert files.current_umask() == 0o027
    assert os.umask(0o027) == 0o027  # still what the fixture set


def test_current_umask_without_proc(umask_027, monkeypatch):
    real_open = builtins.open

    def no_proc(path, *a, **kw):
        if str(path).startswith("/proc/"):
            raise FileNotFoundError(path)
        return real_open(path, *a, **kw)

    monkeypatch.setattr(builtins, "open", no_proc)
    assert files.current_umask() == 0o027


def test_written_files_get_the_mode_open_would_give(tmp_path, umask_027):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    written = files.write_text(tmp_path / "sub" / "atomic.txt", "x")
    assert mode_of(written) == mode_of(plain) == 0o640
    assert mode_of(files.write_bytes(tmp_path / "exact.bin", b"x", mode=0o604)) == 0o604


def test_failed_write_leaves_nothing_and_keeps_the_old_file(tmp_path):
    target = files.write_text(tmp_path / "a.json", "old")

    def broken(tmp: Path) -> None:
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        files.atomic_write(target, broken)
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_temporary_file_keeps_the_suffix(tmp_path):
    seen = []
    files.atomic_write(tmp_path / "picture.png", lambda tmp: (seen.append(tmp.name), tmp.write_bytes(b"")))
    assert seen[0].endswith(".png") and seen[0] != "picture.png"


def test_concurrent_writers_never_collide(tmp_path):
    """Eight threads replacing one file: every write lands whole, no temporary file is shared or left."""
    target = tmp_path / "shared.txt"
    errors = []

    def writer(k: int) -> None:
        try:
            for _ in range(50):
                files.write_text(target, f"{k}\n" * 1000)
        except Exception as e:  # collected: pytest does not see exceptions in threads
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    lines = target.read_text().splitlines()
    assert len(lines) == 1000 and len(set(lines)) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["shared.txt"]


def test_write_json_is_strict(tmp_path):
    path = files.write_json(tmp_path / "ok.json", {"a": [1, 2.5]})
    assert json.loads(path.read_text()) == {"a": [1, 2.5]} and path.read_text().endswith("}\n")
    with pytest.raises(ValueError):
        files.write_json(tmp_path / "nan.json", {"a": float("nan")})
    assert not (tmp_path / "nan.json").exists()


def test_ament_index_files_in_a_prefix(tmp_path, umask_027):
    """python -m kpn_ros.ament: marker, package.xml, an executable script and the config files, idempotent."""
    with pytest.raises(FileNotFoundError, match="keypoint_node"):
        ament.install_ament_index(tmp_path)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "keypoint_node").write_text("#!/bin/sh\n")
    for _ in range(2):
        written = ament.install_ament_index(tmp_path)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in written) == [
        "lib/kpn_ros/keypoint_node",
        "share/ament_index/resource_index/packages/kpn_ros",
        "share/kpn_ros/config/keypoint_node.rviz",
        "share/kpn_ros/config/keypoint_node.yaml",
        "share/kpn_ros/package.xml",
    ]
    for dest, src in ament.ament_files(tmp_path).items():
        assert dest.read_bytes() == src.read_bytes()
        assert mode_of(dest) == (0o755 if dest.name == "keypoint_node" else 0o644)
    assert "<name>kpn_ros</name>" in (tmp_path / "share" / "kpn_ros" / "package.xml").read_text()
    assert ament.main(["--prefix", str(tmp_path)]) == 0
    assert sorted(p.name for p in (tmp_path / "lib" / "kpn_ros").iterdir()) == ["keypoint_node"]
