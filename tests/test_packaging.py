"""The package as a user gets it: an sdist of the tracked files, installed (not editable) into a fresh venv.

The venv has no system site-packages, so a dependency missing from pyproject.toml
fails here. Only torch is installed first, pinned like the Makefile's (the CPU build
on this machine's disk): unpinned, pip could pull a CUDA build. Everything then runs
from outside the source tree: the three console scripts, ``ros2 run``'s files and the
shipped model.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parent.parent
TORCH = os.environ.get("TORCH", f"torch=={torch.__version__.split('+')[0]}")


def run(cmd: list, cwd: Path, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}  # nothing from the repo
    cmd = [str(c) for c in cmd]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, **kw)


def sdist_of_tracked_files(dest: Path) -> Path:
    """Build the sdist from a copy of the files git tracks (a clean clone, without build litter)."""
    src = dest / "src"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout.split(b"\0")
    for rel in filter(None, files):
        target = src / os.fsdecode(rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        if (REPO / os.fsdecode(rel)).is_file():  # deleted but not yet committed files are skipped
            shutil.copy2(REPO / os.fsdecode(rel), target)  # with its mode: lib/kpn_ros/keypoint_node is executable
    code = "import sys; from setuptools import build_meta; print(build_meta.build_sdist(sys.argv[1]))"
    proc = run([sys.executable, "-c", code, dest / "dist"], cwd=src)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dest / "dist" / proc.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_sdist_installs_into_a_fresh_venv_and_works(tmp_path):
    sdist = sdist_of_tracked_files(tmp_path)
    with tarfile.open(sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    for needed in ("LICENSE", "kpn_ros/setup.cfg", "kpn_ros/package.xml", "kpn_ros/resource/kpn_ros",
                   "kpn_ros/resource/pip/keypoint_node", "kpn_core/models/default.safetensors"):  # fmt: skip
        assert needed in names, f"the sdist lacks {needed}"

    venv = tmp_path / "venv"
    assert run([sys.executable, "-m", "venv", venv], cwd=tmp_path).returncode == 0
    py, bin_ = venv / "bin" / "python", venv / "bin"
    for spec in (TORCH, f"{sdist}[ros]"):
        proc = run([py, "-m", "pip", "install", "-q", "--no-compile", spec], cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]

    for script in ("kpn", "sfm-labels"):
        proc = run([bin_ / script, "--help"], cwd=tmp_path, timeout=120)
        assert proc.returncode == 0 and "usage:" in proc.stdout, proc.stderr[-2000:]
    # The node has no --help (it is a ROS node): a bad parameter shows that it starts, reads
    # its parameters and refuses them with one line and exit status 2.
    proc = run([bin_ / "keypoint_node", "--ros-args", "-p", "precision:=fp64"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 2 and "parameter precision" in proc.stderr, proc.stderr[-2000:]
    runner = venv / "lib" / "kpn_ros" / "keypoint_node"  # what `ros2 run kpn_ros keypoint_node` executes
    assert os.access(runner, os.X_OK)
    assert (venv / "share" / "ament_index" / "resource_index" / "packages" / "kpn_ros").is_file()

    check = (
        "import numpy as np, kpn_core, kpn_core.demo as d; from kpn_core import Detector; "
        "assert 'site-packages' in kpn_core.__file__, kpn_core.__file__; "
        "det = Detector.from_checkpoint(d.SHIPPED_MODEL); p = det(np.zeros((48, 64, 3), np.uint8)); "
        "print(det.num_keypoints, p.uv.shape, np.isfinite(p.points_cam).all())"
    )
    proc = run([py, "-c", check], cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    n = int(proc.stdout.split()[0])
    assert proc.stdout.strip() == f"{n} ({n}, 2) True"
