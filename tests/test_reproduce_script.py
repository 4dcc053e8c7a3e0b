"""benchmarks/reproduce_default.sh's control flow, with a stand-in for the kpn command that logs its calls.

The training itself is hours (docs/models.md); what is checked here is which `kpn` calls the
script makes: every finished step skipped, a stopped stage resumed (the run knows its data), a
new stage started with the recipe's flags, and a stage finished by another recipe refused.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from kpn_core.checkpoint import read_header

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "reproduce_default.sh"
STAGE1 = ROOT / "kpn_core" / "models" / "car64-strided-points.safetensors"


FAKE_KPN = (  # logs its arguments and makes the --out folder (train) or file (calibrate), as kpn would
    '#!/bin/sh\nprintf "%s\\n" "$*" >> {log}\nkind=$1\n'
    'while [ $# -gt 0 ]; do [ "$1" = --out ] && out=$2; shift; done\n'
    '{extra}'
    'case $kind in train) mkdir -p "$out" ;; calibrate) : > "$out" ;; esac; exit 0\n'
)


def kpn_calls(
    runs: Path,
    tmp_path: Path,
    stage1: Path | None = STAGE1,
    extra: str = "",
    script: Path = SCRIPT,
    env: dict[str, str] | None = None,
) -> list[list[str]]:
    """Run the script on ``runs`` (from the shipped stage 1 unless ``stage1`` is None) and return the
    argument lists it gave kpn; ``extra``: shell lines the stand-in runs first, with ``$out`` set;
    ``env``: more environment (the script's own variables are cleared otherwise)."""
    log = tmp_path / "calls.txt"
    fake = tmp_path / "kpn"
    fake.write_text(FAKE_KPN.format(log=shlex.quote(str(log)), extra=extra))
    fake.chmod(0o755)
    env = {**{k: v for k, v in os.environ.items() if k not in ("STAGE1", "SUPERVISED")}, **(env or {})}
    env.update(KPN=str(fake), PY="true")
    if stage1 is not None:
        env["STAGE1"] = str(stage1)
    subprocess.run(["bash", str(script), str(runs)], env=env, check=True, capture_output=True, text=True, timeout=60)
    calls = [line.split() for line in log.read_text().splitlines()] if log.exists() else []
    log.unlink(missing_ok=True)
    return calls


def data_ready(r: Path) -> Path:
    """A run folder whose data exist, so that only the training stages and calibration are left."""
    for d in ("pool", "cars_train", "cars_val", "cars_check", "cars_onet", "cars_onet8k", "eval14"):
        (r / d).mkdir(parents=True)
    return r


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    return data_ready(tmp_path / "runs")


def test_a_new_stage_gets_the_recipe(runs, tmp_path):
    onet, onet_shipped, train, *later, calibrate = kpn_calls(runs, tmp_path)
    assert onet[:3] == ["train", "--out", "onet"] and "--onet-only" in onet and "--init-checkpoint" not in onet
    assert onet_shipped[:5] == ["train", "--out", "onet_shipped", "--data", "cars_onet8k"]
    assert "--onet-only" in onet_shipped and "--steps 50000" in " ".join(onet_shipped)
    assert train[:3] == ["train", "--out", "stage3"] and "--resume" not in train
    flags = " ".join(train)
    for flag in ("--data cars_train", "--val cars_val", "--preset small", "--onet-mode pretrained",
                 "--onet-checkpoint onet/model.safetensors", f"--init-checkpoint {STAGE1}",
                 "--loss-rigidity 3", "--loss-pose-noise 0.05", "--loss-separation-delta 0.3", "--seed 2"):  # fmt: skip
        assert flag in flags, flag
    starts = ("stage3", "stage5", "stage6", "stage7")  # trained on four times at half the rate, each from the last
    for call, start, seed in zip(later, starts, (5, 6, 7, 8), strict=True):
        assert call[:3] == ["train", "--out", f"stage{seed}"]
        flags = " ".join(call)
        for flag in ("--data cars_train", "--onet-mode pretrained", "--onet-checkpoint onet_shipped/model.safetensors",
                     f"--init-checkpoint {start}/model.safetensors", "--lr 2.5e-4", "--loss-rigidity 3",
                     f"--seed {seed}"):  # fmt: skip
            assert flag in flags, flag
    assert all(c[-2:] == ["--threads", "2"] for c in (onet, onet_shipped, train, *later))  # alone: every thread
    assert calibrate[:4] == ["calibrate", "stage8", "--onet", "onet_shipped"]
    # the script's file gets the shipped file's card line (the stand-in logs it split at its spaces)
    assert f"--note {read_header(ROOT / 'kpn_core' / 'models' / 'default.safetensors')[1]['note']} --out" in " ".join(
        calibrate
    )


def test_from_scratch_the_onets_run_beside_stage_one(runs, tmp_path):
    calls = kpn_calls(runs, tmp_path, stage1=None)
    outs = [c[2] for c in calls[:8]]
    assert sorted(outs[:3]) == ["onet", "onet_shipped", "stage1"]
    assert outs[3:] == ["stage3", "stage5", "stage6", "stage7", "stage8"]
    assert calls[8][:2] == ["calibrate", "stage8"] and len(calls) == 9
    assert outs.index("onet") < outs.index("onet_shipped")  # one after the other, beside stage 1
    assert all(c[-2:] == ["--threads", "1"] for c in calls[:3])  # a thread each
    assert calls[3][-2:] == ["--threads", "2"] and "--init-checkpoint stage1/model.safetensors" in " ".join(calls[3])
    assert all(c[-2:] == ["--threads", "2"] for c in calls[4:8])


def test_the_supervised_baseline_is_trained_as_the_keypoint_network_was(runs, tmp_path):
    """SUPERVISED=1: after the default's stages and calibration, stages 3 and 5 to 8 again in
    supervised/, each call the default's own with --supervised and its starts moved into supervised/."""
    calls = kpn_calls(runs, tmp_path, env={"SUPERVISED": "1"})
    outs = [c[2] for c in calls if c[0] == "train"]
    ours = ["stage3", "stage5", "stage6", "stage7", "stage8"]
    assert outs == ["onet", "onet_shipped", *ours, *(f"supervised/{o}" for o in ours)]
    assert [c[0] for c in calls].index("calibrate") == 7  # the default is calibrated before the baseline trains
    by_out = {c[2]: c for c in calls if c[0] == "train"}
    for ours_out in ours:
        theirs = by_out[f"supervised/{ours_out}"]
        assert theirs[-3:] == ["--supervised", "--threads", "2"]
        expected = [a.replace("stage", "supervised/stage") if a.endswith("/model.safetensors") else a
                    for a in by_out[ours_out]]  # fmt: skip
        assert theirs[3:-3] == expected[3:-2], ours_out  # the same flags, stage 3 from the same stage 1
    assert f"--init-checkpoint {STAGE1}" in " ".join(by_out["supervised/stage3"])
    assert "--init-checkpoint supervised/stage7/model.safetensors" in " ".join(by_out["supervised/stage8"])
    assert kpn_calls(runs, tmp_path, env={"SUPERVISED": "1"}) == []  # all done: nothing again
    assert not any(c[0] == "train" and "supervised" in c[2] for c in kpn_calls(data_ready(tmp_path / "r2"), tmp_path))


def test_a_failed_stage_stops_the_one_beside_it(runs, tmp_path):
    """The O-Net stage fails at once: stage 1 (a stand-in that would take 30 s) is sent SIGTERM,
    nothing after them runs, and the script ends with the failure's status."""
    extra = (
        'if [ "$out" = stage1 ]; then trap \'echo "stopped stage1" >> {log}; kill $!; exit 143\' TERM; '
        'sleep 30 & wait $!; fi\n'
        '[ "$out" = onet ] && exit 1\n'
    ).format(log=shlex.quote(str(tmp_path / "calls.txt")))
    with pytest.raises(subprocess.CalledProcessError) as e:
        kpn_calls(runs, tmp_path, stage1=None, extra=extra)
    assert e.value.returncode == 1
    lines = (tmp_path / "calls.txt").read_text().splitlines()
    later = ("stage3", "stage5", "stage6", "stage7", "stage8", "onet_shipped")
    assert "stopped stage1" in lines and not any(s in line for line in lines for s in later)
    assert not (runs / "stage1" / "done").exists() and not (runs / "onet" / "done").exists()


def test_finished_steps_are_skipped_and_a_stopped_stage_resumes(runs, tmp_path):
    kpn_calls(runs, tmp_path)
    assert kpn_calls(runs, tmp_path) == []  # everything done
    (runs / "stage8" / "done").unlink()
    (runs / "stage8" / "config.json").write_text("{}")
    (runs / "default.safetensors").unlink()
    train, calibrate = kpn_calls(runs, tmp_path)
    assert train == ["train", "--out", "stage8", "--resume", "--threads", "2"]  # the run knows its data
    assert calibrate[:2] == ["calibrate", "stage8"]


def test_an_edit_to_the_script_during_a_run_changes_nothing_in_it(runs, tmp_path):
    """bash reads a script as it goes; this one is a single brace group, read whole before it runs. A
    copy of it gets a longer header comment, written in place, while its stage 3 trains: the
    stages after it are those of a run left alone."""
    expected = kpn_calls(data_ready(tmp_path / "runs_alone"), tmp_path)
    copy = tmp_path / "checkout" / "benchmarks" / SCRIPT.name
    copy.parent.mkdir(parents=True)
    copy.write_text(SCRIPT.read_text())
    edit = (  # `>` truncates the same file: the inode bash has open
        f'[ "$out" = stage3 ] && {{ c=$(cat {shlex.quote(str(copy))}); '
        f'printf "%s\\n" "$c" | sed "2s/^#/# (a comment made longer)/" > {shlex.quote(str(copy))}; }}\n'
    )
    assert kpn_calls(runs, tmp_path, extra=edit, script=copy) == expected
    assert "(a comment made longer)" in copy.read_text().splitlines()[1]


def test_a_stage_done_by_another_recipe_is_refused(runs, tmp_path):
    (runs / "onet").mkdir()
    (runs / "onet" / "done").write_text("--data cars_onet --steps 10\n")
    with pytest.raises(subprocess.CalledProcessError) as e:
        kpn_calls(runs, tmp_path)
    assert e.value.returncode == 2 and "onet was made by another recipe" in e.value.stderr
    assert not (tmp_path / "calls.txt").exists()  # nothing ran


def test_a_model_calibrated_by_another_recipe_is_refused_before_any_training(runs, tmp_path):
    """A folder an older recipe finished (its stages match, its calibrated file is another stage's)
    is refused at once, not after hours of the stages it lacks."""
    kpn_calls(runs, tmp_path)
    assert (runs / "default.done").read_text().startswith("calibrate stage8 ")
    for stage in ("stage7", "stage8"):  # the six-stage recipe had neither
        shutil.rmtree(runs / stage)
    for record in ("calibrate stage6 --onet onet_shipped\n", None):  # another stage's, and none at all
        if record is None:
            (runs / "default.done").unlink()
        else:
            (runs / "default.done").write_text(record)
        with pytest.raises(subprocess.CalledProcessError) as e:
            kpn_calls(runs, tmp_path)
        assert e.value.returncode == 2 and "default.safetensors was made by another recipe" in e.value.stderr
        assert not (tmp_path / "calls.txt").exists()  # nothing trained


def test_help_prints_the_header_and_an_unknown_option_is_refused(tmp_path):
    run = subprocess.run(["bash", str(SCRIPT), "--help"], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert run.returncode == 0 and run.stdout.startswith("Reproduce kpn_core/models/default.safetensors")
    assert "eight training stages" in run.stdout and "set -euo" not in run.stdout
    bad = subprocess.run(["bash", str(SCRIPT), "--fast"], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert bad.returncode == 2 and "unknown option --fast" in bad.stderr and list(tmp_path.iterdir()) == []


def test_the_two_default_files_get_two_labels():
    """The script's last step tables RUNS/default.safetensors against the shipped default.safetensors."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("eval_table", ROOT / "benchmarks" / "eval_table.py")
    eval_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(eval_table)
    labels = eval_table.model_labels([Path("runs/default.safetensors"), ROOT / "kpn_core/models/default.safetensors"])
    assert labels == ["runs/default", "models/default"]
    assert eval_table.model_labels([Path("runs/s3/model.safetensors"), Path("x/other.safetensors")]) == ["s3", "other"]
    here = Path.cwd().name  # the script runs it in RUNS, on a bare default.safetensors
    assert eval_table.model_labels([Path("default.safetensors"), Path("/m/models/default.safetensors")]) == [
        f"{here}/default", "models/default"]  # fmt: skip
    with pytest.raises(ValueError, match="x/default"):
        eval_table.model_labels([Path("a/x/default.safetensors"), Path("b/x/default.safetensors")])
