"""The package as a user gets it: an sdist of the tracked files, installed (not editable) into a fresh venv.

The venv has no system site-packages, so a base dependency missing from pyproject.toml
fails here; the extras' imports are checked against pyproject.toml through the installed
distributions' metadata (``test_every_third_party_import_is_a_declared_dependency``), and
the ROS node runs from an installed wheel in tests/test_ros_node.py, so the fresh venv
takes the base install only (the ROS wheels would double this test's time). Only torch
is installed first, pinned like the Makefile's (the CPU build on this machine's disk):
unpinned, pip could pull a CUDA build. Everything then runs from outside the source
tree: the console scripts, ``ros2 run``'s files and the shipped model.
"""

from __future__ import annotations

import ast
import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tomllib
from pathlib import Path

import pytest
import torch
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parent.parent
TORCH = os.environ.get("TORCH", f"torch=={torch.__version__.split('+')[0]}")


def run(cmd: list, cwd: Path, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}  # nothing from the repo
    cmd = [str(c) for c in cmd]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, **kw)


# What each package may import beyond the base dependencies.
EXTRAS_OF = {"kpn_ros": ("ros",), "kpn_core": ("onnx",), "sfm_labels": ()}


def normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def imported_top_level_modules(path: Path) -> set[str]:
    """Top-level names of the absolute imports in one source file (at any depth: lazy imports count)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def installed_by(requirements: list[str]) -> set[str]:
    """Normalised names of the distributions that installing ``requirements`` brings, transitively
    (from the installed distributions' metadata; markers evaluated with their requested extras)."""
    seen, todo = set(), [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        if (key := (normalised(req.name), frozenset(req.extras))) in seen:
            continue
        seen.add(key)
        try:
            deps = importlib.metadata.requires(req.name) or []
        except importlib.metadata.PackageNotFoundError:
            continue  # not installed here: its own imports cannot be checked, its name still counts
        for dep in map(Requirement, deps):
            if dep.marker is None or any(dep.marker.evaluate({"extra": e}) for e in (*req.extras, "")):
                todo.append(dep)
    return {name for name, _ in seen}


def test_every_third_party_import_is_a_declared_dependency():
    """What a fresh `pip install kpn[...]` needs: each package's third-party imports come from
    pyproject.toml's dependencies (plus the extra that package belongs to), directly or through them.

    The oracle is the installed distributions' metadata (importlib.metadata), not a list kept here.
    """
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    owners = importlib.metadata.packages_distributions()  # top-level module -> distributions
    local = set(sys.stdlib_module_names) | set(EXTRAS_OF)
    missing = []
    for package, extras in EXTRAS_OF.items():
        allowed = installed_by(
            project["dependencies"] + [r for e in extras for r in project["optional-dependencies"][e]]
        )
        for path in sorted((REPO / package).rglob("*.py")):
            if path.name == "setup.py":  # kpn_ros/setup.py is colcon's, run by setuptools itself
                continue
            for module in sorted(imported_top_level_modules(path) - local):
                if not {normalised(d) for d in owners.get(module, [])} & allowed:
                    missing.append(f"{path.relative_to(REPO)} imports {module} ({owners.get(module, 'not installed')})")
    assert not missing, "\n".join(missing)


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
    assert run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp_path).returncode == 0
    py, bin_ = venv / "bin" / "python", venv / "bin"
    for spec in (TORCH, str(sdist)):  # this environment's pip installs into the venv (pip --python)
        proc = run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-compile", spec], cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]

    for script in ("kpn", "sfm-labels"):
        proc = run([bin_ / script, "--help"], cwd=tmp_path, timeout=120)
        assert proc.returncode == 0 and "usage:" in proc.stdout, proc.stderr[-2000:]
    assert os.access(bin_ / "keypoint_node", os.X_OK)  # it runs (with the ros extra) in tests/test_ros_node.py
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
