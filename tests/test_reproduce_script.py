"""benchmarks/reproduce_default.sh's control flow, with a stand-in for the kpn command that logs its calls.

The training itself is hours (docs/models.md); what is checked here is which `kpn` calls the
script makes: every finished step skipped, a stopped stage resumed with the data it needs (its
config.json holds everything else), a new stage started with the recipe's flags.
"""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "reproduce_default.sh"
STAGE1 = ROOT / "kpn_core" / "models" / "car64-strided-points.safetensors"


def kpn_calls(runs: Path, tmp_path: Path) -> list[list[str]]:
    """Run the script on ``runs`` (from the shipped stage 1) and return the argument lists it gave kpn."""
    log = tmp_path / "calls.txt"
    fake = tmp_path / "kpn"
    fake.write_text(  # logs its arguments and makes the --out folder, as kpn train would
        f'#!/bin/sh\nprintf "%s\\n" "$*" >> {shlex.quote(str(log))}\n'
        'while [ $# -gt 0 ]; do [ "$1" = --out ] && mkdir -p "$2"; shift; done; exit 0\n'
    )
    fake.chmod(0o755)
    env = {**os.environ, "KPN": str(fake), "PY": "true", "STAGE1": str(STAGE1)}
    subprocess.run(["bash", str(SCRIPT), str(runs)], env=env, check=True, capture_output=True, text=True)
    return [line.split() for line in log.read_text().splitlines()] if log.exists() else []


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    """A run folder whose data and O-Net stage exist (so only stage 3 and calibration are left)."""
    r = tmp_path / "runs"
    for d in ("pool", "cars_train", "cars_val", "cars_check", "cars_onet", "eval14", "onet"):
        (r / d).mkdir(parents=True)
    (r / "onet" / "done").touch()
    return r


def test_a_stopped_stage_resumes_with_its_data(runs, tmp_path):
    (runs / "stage3").mkdir()
    (runs / "stage3" / "config.json").write_text("{}")
    train, calibrate = kpn_calls(runs, tmp_path)
    assert train == ["train", "--out", "stage3", "--resume", "--data", "cars_train", "--val", "cars_val",
                     "--threads", "2"]  # fmt: skip
    assert calibrate[:2] == ["calibrate", "stage3"]


def test_a_new_stage_gets_the_recipe(runs, tmp_path):
    train, calibrate = kpn_calls(runs, tmp_path)
    assert train[:3] == ["train", "--out", "stage3"] and "--resume" not in train
    flags = " ".join(train)
    for flag in ("--data cars_train", "--val cars_val", "--preset small", "--onet-mode pretrained",
                 "--loss-rigidity 3", "--loss-pose-noise 0.05", "--loss-separation-delta 0.3", "--seed 2"):  # fmt: skip
        assert flag in flags, flag
    assert calibrate[:2] == ["calibrate", "stage3"]


def test_finished_steps_are_skipped(runs, tmp_path):
    (runs / "stage3").mkdir()
    (runs / "stage3" / "done").touch()
    (runs / "default.safetensors").touch()
    assert kpn_calls(runs, tmp_path) == []


def test_the_two_default_files_get_two_labels():
    """The script's last step tables RUNS/default.safetensors against the shipped default.safetensors."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("eval_table", ROOT / "benchmarks" / "eval_table.py")
    eval_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(eval_table)
    labels = eval_table.model_labels([Path("runs/default.safetensors"), ROOT / "kpn_core/models/default.safetensors"])
    assert labels == ["runs/default", "models/default"]
    assert eval_table.model_labels([Path("runs/s3/model.safetensors"), Path("x/other.safetensors")]) == ["s3", "other"]
    with pytest.raises(ValueError, match="x/default"):
        eval_table.model_labels([Path("a/x/default.safetensors"), Path("b/x/default.safetensors")])
