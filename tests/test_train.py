"""Training loop: exact resume, DDP with two processes, CLI layering and errors, O-Net modes, and learning."""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TINY_MODEL, ddp_train_process, free_port, infinite_loss_on, tiny_config, write_tiny_dataset
from safetensors.torch import load_file

from kpn_core import train_step as step_module
from kpn_core.checkpoint import load_model
from kpn_core.cli import build_parser
from kpn_core.cli import main as kpn_main
from kpn_core.cli.train import ALIASES, DERIVED, flag_name, resolve_config
from kpn_core.config import LossConfig, ModelConfig, TrainConfig, from_dict, preset, to_dict, validate_config
from kpn_core.data import PairBatchSampler, PairDataset
from kpn_core.geometry import intrinsics_from_fov
from kpn_core.metrics import onet_flag_accuracy, rotation_errors_deg, summarize_errors
from kpn_core.predict import Detector
from kpn_core.run_files import read_run_config
from kpn_core.train import train
from kpn_core.train_log import loss_names
from kpn_core.train_step import uses_true_flag

# TINY_MODEL as kpn train flags
TINY_FLAGS = ["--size", "16", "--channels", "4", "--onet-channels", "4", "--dilations", "1,2", "--keypoints", "4"]


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "model.safetensors"))


# ----------------------------------------------------------------------------- resume


def test_resume_continues_exactly(tiny, tmp_path):
    """24 steps straight == 4 steps, stop, resume 20: identical weights, optimizer state and losses.

    The stop falls before the orientation-flag switch (step 5 of 24) and the resumed
    part crosses an epoch boundary (18 steps per epoch), with pose noise on and the
    learning rate falling along the cosine schedule from step 2.
    """
    from kpn_core.train_step import learning_rate

    cfg = tiny_config(lr_schedule="cosine", lr_decay_start=2, lr_min_ratio=0.1)
    assert not uses_true_flag(round(0.225 * 24), cfg) and uses_true_flag(4, cfg)
    straight = train(cfg, tiny, tmp_path / "straight", progress=False, threads=1)
    first = train(cfg, tiny, tmp_path / "killed", progress=False, threads=1, until_step=4)
    assert first.step == 4
    resumed = train(cfg, tiny, tmp_path / "killed", resume=True, progress=False, threads=1)
    assert straight.step == resumed.step == 24
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "killed")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    sa = torch.load(tmp_path / "straight" / "state.pt", weights_only=True)
    sb = torch.load(tmp_path / "killed" / "state.pt", weights_only=True)
    state_a, state_b = sa["optimizer"]["state"], sb["optimizer"]["state"]
    lrs = {sa["optimizer"]["param_groups"][0]["lr"], sb["optimizer"]["param_groups"][0]["lr"]}
    assert lrs == {learning_rate(23, cfg)} and learning_rate(23, cfg) == pytest.approx(0.1 * cfg.lr)
    assert sorted(state_a) == sorted(state_b) == sorted(sa["optimizer"]["param_groups"][0]["params"])  # every parameter
    for i in state_a:
        assert state_a[i].keys() == state_b[i].keys() == {"step", "exp_avg", "exp_avg_sq"}
        for k in state_a[i]:
            assert torch.equal(state_a[i][k], state_b[i][k]), (i, k)
    # and the weights did move
    init = train(dataclasses.replace(cfg, steps=1), tiny, tmp_path / "one", progress=False, threads=1)
    assert any(not torch.equal(a[k], weights(init.model_path.parent)[k]) for k in a if "conv" in k or "weight" in k)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_saves_the_step_and_resume_continues_exactly(tiny, tmp_path, monkeypatch, signum):
    """Ctrl-C / SIGTERM during step 7 of 24: that step finishes and is saved (no checkpoint was due),
    the run ends as the signal would have, and resuming gives the weights of 24 steps straight."""
    from kpn_core import train as train_module
    from kpn_core.errors import Terminated

    cfg = tiny_config(checkpoint_every=100)
    straight = train(cfg, tiny, tmp_path / "straight", progress=False, threads=1)
    real_step = train_module.train_step

    def step_then_signal(net, optimizer, micro, step, *args):
        out = real_step(net, optimizer, micro, step, *args)
        if step == 6:  # the 7th step
            os.kill(os.getpid(), signum)
        return out

    monkeypatch.setattr(train_module, "train_step", step_then_signal)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(Terminated if signum == signal.SIGTERM else KeyboardInterrupt) as raised:
        train(cfg, tiny, tmp_path / "stopped", progress=False, threads=1)
    assert (raised.type is Terminated) == (signum == signal.SIGTERM)
    assert {s: signal.getsignal(s) for s in handlers} == handlers  # the process's own handlers are back
    state = torch.load(tmp_path / "stopped" / "state.pt", weights_only=True)
    assert state["step"] == 7
    rows = (tmp_path / "stopped" / "log.csv").read_text().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["4", "7"]  # the partial window is logged
    monkeypatch.undo()
    resumed = train(cfg, tiny, tmp_path / "stopped", resume=True, progress=False, threads=1)
    assert straight.step == resumed.step == 24
    a, b = weights(tmp_path / "straight"), weights(tmp_path / "stopped")
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_run_files_and_model_info(tiny, tmp_path):
    cfg = tiny_config(steps=6)
    result = train(cfg, tiny, tmp_path / "run", val_dir=tiny, progress=False, threads=1)
    run = tmp_path / "run"
    assert json.loads((run / "config.json").read_text()) == to_dict(cfg)
    model, info = load_model(run / "model")
    assert info["train_config"] == to_dict(cfg) and info["step"] == 6
    val = summarize_errors(rotation_errors_deg(model, PairDataset(tiny, size=16), torch.device("cpu"), max_pairs=6))
    acc = onet_flag_accuracy(model, PairDataset(tiny, size=16), torch.device("cpu"), max_pairs=6)
    # The saved weights' validation figures: equal up to float summation order, which oneDNN's AVX2
    # kernels change with the thread count (training validated on one thread, this on the default).
    assert info["val"] == pytest.approx({"step": 6, **val, "onet_accuracy": acc}, rel=1e-5)
    assert [v["step"] for v in result.val_history] == [0, 6]  # untrained figure first
    state = torch.load(run / "state.pt", weights_only=True)  # no pickled code needed
    assert state["step"] == 6 and state["world_size"] == 1
    rows = (run / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,elapsed_s,images_per_s,loss,pose,consistency")
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "4", "6"]
    assert not list(run.glob(".*.tmp*"))  # atomic writes leave no temporaries


def test_model_file_records_its_category_and_the_lens_it_was_trained_under(tmp_path):
    """Training reads the network's depths in each view's camera, so a model trained through a 35-degree lens
    judges distance under that lens: the Detector must move depths from it (not from the renderer's 20)."""
    data = write_tiny_dataset(tmp_path / "wide", fov_deg=35.0, size=32)
    train(tiny_config(steps=2), data, tmp_path / "run", progress=False, threads=1)
    _, info = load_model(tmp_path / "run")
    assert info["category"] == "test"
    size = tiny_config().model.image_size  # 16: the stored 32 px views' lens at the network's input
    np.testing.assert_allclose(Detector.from_checkpoint(tmp_path / "run").K_model,
                               intrinsics_from_fov(35.0, size, size).numpy(), atol=1e-5)
    assert not np.allclose(intrinsics_from_fov(35.0, size, size).numpy(), intrinsics_from_fov(20.0, size, size).numpy())


def test_log_columns_follow_the_objective():
    base = TrainConfig(onet_mode="pretrained")
    replace = dataclasses.replace
    assert loss_names(base) == ["pose", "consistency", "separation", "silhouette", "variance"]
    assert loss_names(replace(base, loss=LossConfig(rigidity=1.0))) == [*loss_names(base), "rigidity"]
    assert loss_names(replace(base, onet_mode="joint")) == [*loss_names(base), "orientation"]
    assert loss_names(replace(base, supervised=True)) == ["landmarks"]
    assert loss_names(replace(base, onet_only=True)) == ["orientation"]


def test_resume_refuses_other_settings_and_fresh_runs_refuse_existing_ones(tiny, tmp_path):
    cfg = tiny_config(steps=2)
    train(cfg, tiny, tmp_path / "run", progress=False, threads=1)
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train(cfg, tiny, tmp_path / "run", progress=False, threads=1)
    with pytest.raises(ValueError, match="cannot resume with a different lr"):
        train(dataclasses.replace(cfg, lr=0.5), tiny, tmp_path / "run", resume=True, progress=False, threads=1)
    with pytest.raises(FileNotFoundError, match="config.json"):
        train(cfg, tiny, tmp_path / "nothing", resume=True, progress=False, threads=1)
    # more steps is a legitimate change
    assert (
        train(dataclasses.replace(cfg, steps=4), tiny, tmp_path / "run", resume=True, progress=False, threads=1).step
        == 4
    )


def test_sampler_is_deterministic_sharded_and_resumable():
    s0 = PairBatchSampler(23, 3, seed=5, rank=0, world_size=2)
    s1 = PairBatchSampler(23, 3, seed=5, rank=1, world_size=2)
    assert s0.per_epoch == 3  # 23 // (3 * 2)
    e0, e1 = s0.epoch_batches(0), s1.epoch_batches(0)
    flat0, flat1 = sum(e0, []), sum(e1, [])
    assert not set(flat0) & set(flat1) and len(set(flat0)) == 9
    assert e0 == PairBatchSampler(23, 3, seed=5, rank=0, world_size=2).epoch_batches(0)
    assert s0.epoch_batches(1) != e0
    it = iter(s0)
    straight = [next(it) for _ in range(8)]
    resumed = iter(PairBatchSampler(23, 3, seed=5, rank=0, world_size=2, start_step=4))
    assert [next(resumed) for _ in range(4)] == straight[4:]
    with pytest.raises(ValueError, match="fewer than one batch"):
        PairBatchSampler(5, 3, seed=0, world_size=2)


@pytest.mark.parametrize(
    "change, culprit",
    [
        ({"onet_mode": "both"}, "onet_mode"),
        ({"onet_mode": "pretrained"}, "onet_checkpoint"),
        ({"precision": "fp16"}, "precision"),
        ({"steps": 0}, "steps"),
        ({"lr": -1.0}, "lr"),
        ({"flag_switch_fraction": 1.5}, "flag_switch_fraction"),
        ({"lr_schedule": "linear"}, "lr_schedule must be one of"),
        ({"lr_decay_start": -1}, "lr_decay_start must be >= 0"),
        ({"lr_min_ratio": 0.0}, "lr_min_ratio must be in"),
        ({"num_workers": -1}, "num_workers"),
        ({"model": dataclasses.replace(TINY_MODEL, num_keypoints=2)}, "num_keypoints"),
    ],
)
def test_validate_config_names_the_bad_setting(change, culprit):
    with pytest.raises(ValueError, match=culprit):
        validate_config(tiny_config(**change))


def test_learning_rate_schedule():
    from kpn_core.train_step import learning_rate

    constant = tiny_config(steps=101, lr=1e-3)
    assert {learning_rate(s, constant) for s in (0, 50, 100)} == {1e-3}
    cfg = dataclasses.replace(constant, lr_schedule="cosine", lr_decay_start=20, lr_min_ratio=0.1)
    lr = [learning_rate(s, cfg) for s in range(101)]
    assert lr[0] == lr[20] == 1e-3  # full rate until the decay starts
    assert lr[60] == pytest.approx(0.5 * (1e-3 + 1e-4))  # half way down the cosine: the mean of the ends
    assert lr[100] == pytest.approx(1e-4)  # the last step: lr_min_ratio x lr
    assert all(a >= b for a, b in zip(lr[:-1], lr[1:], strict=True))  # never rises
    assert learning_rate(0, dataclasses.replace(cfg, steps=21)) == 1e-3  # no room to decay: the full rate


def test_flag_schedule():
    cfg = tiny_config(steps=100, flag_switch_fraction=0.25)
    assert [uses_true_flag(s, cfg) for s in (0, 24, 25, 99)] == [True, True, False, False]
    for mode in ("pretrained", "none"):
        assert not uses_true_flag(0, dataclasses.replace(cfg, onet_mode=mode))


# ----------------------------------------------------------------------------- distributed


@pytest.mark.slow
def test_ddp_two_processes_on_cpu(tiny, tmp_path):
    """torchrun with 2 gloo processes: one run, rank 0 writes, both shards train."""
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "kpn_core.cli",
           "train", "--data", str(tiny), "--out", str(run), *TINY_FLAGS, "--steps", "6", "--batch", "2",
           "--workers", "0", "--log-every", "2", "--device", "cpu", "--no-progress", "--precision", "fp32"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("model.safetensors (step 6)") == 1  # only rank 0 reports
    _, info = load_model(run)
    assert info["world_size"] == 2 and info["step"] == 6
    rows = (run / "log.csv").read_text().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["2", "4", "6"]
    with pytest.raises(ValueError, match="same number"):
        train(dataclasses.replace(read_run_config(run), steps=8), tiny, run, resume=True, progress=False, threads=1)


def test_non_finite_loss_stops_the_run(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(step_module, "pair_loss", step_module.pair_loss)  # restored after the test
    infinite_loss_on({0})
    with pytest.raises(FloatingPointError, match="non-finite training loss between steps 0 and 1"):
        train(tiny_config(log_every=1), tiny, tmp_path / "run", progress=False, threads=1)
    assert not (tmp_path / "run" / "model.safetensors").exists()  # the first checkpoint would be at step 6
    # Before the first loss check: the diverged weights give non-finite keypoints.
    with pytest.raises(FloatingPointError, match="non-finite keypoints at step 1"):
        train(tiny_config(log_every=4), tiny, tmp_path / "run2", progress=False, threads=1)


@pytest.mark.slow
def test_non_finite_loss_stops_every_ddp_process(tiny, tmp_path):
    """Two gloo processes, the loss infinite on rank 1 only: both stop at the same check.

    With the check on rank 0 alone, rank 1 went on into the next gradient all_reduce
    (where NCCL waits forever), and the run only failed a step later, on NaN weights.
    """
    ctx = multiprocessing.get_context("spawn")
    results = ctx.Queue()
    cfg, port = tiny_config(log_every=1), free_port()
    procs = [ctx.Process(target=ddp_train_process,
                         args=(r, 2, port, cfg, tiny, tmp_path / "run", results, frozenset({1})))
             for r in range(2)]  # fmt: skip
    for p in procs:
        p.start()
    try:
        outcomes = dict(results.get(timeout=120) for _ in procs)
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
    assert sorted(outcomes) == [0, 1]
    for rank, outcome in outcomes.items():
        assert outcome.startswith("FloatingPointError: non-finite training loss between steps 0 and 1"), (rank, outcome)


# ----------------------------------------------------------------------------- O-Net modes and supervised


def test_pretrained_onet_is_loaded_and_frozen_and_none_has_no_onet(tiny, tmp_path):
    donor = train(tiny_config(steps=3), tiny, tmp_path / "donor", progress=False, threads=1)
    cfg = tiny_config(steps=3, onet_mode="pretrained", onet_checkpoint=str(donor.model_path), seed=1)
    train(cfg, tiny, tmp_path / "frozen", progress=False, threads=1)
    a, b = weights(tmp_path / "donor"), weights(tmp_path / "frozen")
    onet = [k for k in a if k.startswith("onet.")]
    assert onet and all(torch.equal(a[k], b[k]) for k in onet)  # weights and BN statistics untouched
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("backbone."))
    train(tiny_config(steps=2, onet_mode="none"), tiny, tmp_path / "none", progress=False, threads=1)
    assert not any(k.startswith("onet.") for k in weights(tmp_path / "none"))
    header = (tmp_path / "none" / "log.csv").read_text().splitlines()[0]
    assert "orientation" not in header


def test_supervised_baseline_trains_towards_landmarks(tiny, tmp_path):
    cfg = tiny_config(steps=30, supervised=True, onet_mode="none", log_every=10, lr=3e-3)
    train(cfg, tiny, tmp_path / "sup", progress=False, threads=1)
    rows = [r.split(",") for r in (tmp_path / "sup" / "log.csv").read_text().splitlines()]
    col = rows[0].index("landmarks")
    first, last = float(rows[1][col]), float(rows[-1][col])
    assert last < first


# ----------------------------------------------------------------------------- CLI


def parse(*argv: str):
    return build_parser().parse_args(["train", "--data", "D", "--out", "R", *argv])


def test_cli_defaults_equal_library_defaults():
    assert resolve_config(parse()) == TrainConfig()
    assert resolve_config(parse("--preset", "small")) == preset("small")
    strided = resolve_config(parse("--preset", "strided"))
    assert strided == preset("strided") and strided.model.stride == 2
    assert dataclasses.replace(strided.model, stride=1) == preset("small").model  # only the stride differs
    # every config field has a flag (or is derived from another one)
    parser_flags = {
        s for a in build_parser()._subparsers._group_actions[0].choices["train"]._actions for s in a.option_strings
    }
    for section, cls in (("", TrainConfig), ("model", ModelConfig), ("loss", LossConfig)):
        for f in dataclasses.fields(cls):
            if f.name in ("model", "loss", "augment") and section == "" or (section, f.name) in DERIVED:
                continue  # sections (augment: --augment-backgrounds, --no-augment and --config)
            assert flag_name(section, f.name) in parser_flags, f.name
    assert all(a in parser_flags for names in ALIASES.values() for a in names)


def test_cli_layers_preset_config_file_and_flags(tmp_path):
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps({"lr": 0.002, "model": {"channels": 8}, "loss": {"pose": 0.5}}))
    cfg = resolve_config(
        parse(
            "--preset",
            "small",
            "--config",
            str(cfg_file),
            "--channels",
            "12",
            "--keypoints",
            "6",
            "--noise",
            "0.2",
            "--onet-mode",
            "none",
            "--supervised",
            "--dilations",
            "1,2,4",
            "--no-channels-last",
            "--workers",
            "0",
            "--batch",
            "3",
        )
    )
    assert cfg.lr == 0.002 and cfg.loss.pose == 0.5  # from the file
    assert cfg.model.channels == 12 and cfg.model.num_keypoints == 6 and cfg.loss.pose_noise == 0.2  # flags win
    assert cfg.model.image_size == 64 and cfg.steps == preset("small").steps  # from the preset
    assert cfg.onet_mode == "none" and cfg.supervised and cfg.model.dilations == (1, 2, 4)
    assert not cfg.channels_last and cfg.num_workers == 0 and cfg.batch_size == 3
    cfg_file.write_text(json.dumps({"lerning_rate": 1}))
    with pytest.raises(ValueError, match="lerning_rate"):
        resolve_config(parse("--config", str(cfg_file)))
    cfg_file.write_text(json.dumps({"steps": "100", "model": {"channels": 8}}))
    with pytest.raises(ValueError, match=r"c.json: steps must be an integer, got '100'$"):
        resolve_config(parse("--config", str(cfg_file)))


@pytest.mark.parametrize(
    "data, message",
    [
        ({"steps": 10.0}, "steps must be an integer, got 10.0"),
        ({"steps": True}, "steps must be an integer, got True"),
        ({"supervised": 1}, "supervised must be true or false, got 1"),
        ({"lr": "0.1"}, "lr must be a number, got '0.1'"),
        ({"onet_checkpoint": 3}, "onet_checkpoint must be a string, got 3"),
        ({"model": {"num_keypoints": "10"}}, "model.num_keypoints must be an integer, got '10'"),
        ({"model": {"dilations": [1, 2.5]}}, r"model.dilations must be a list of integers, got \[1, 2.5\]"),
        ({"model": 3}, "model must be a JSON object of ModelConfig fields, got 3"),
        ({"loss": {"pose_weight": 1.0}}, "unknown LossConfig field loss.'pose_weight'"),
    ],
)
def test_from_dict_checks_types_and_names_the_field(data, message):
    with pytest.raises(ValueError, match=message) as e:
        from_dict(TrainConfig, data)
    assert "\n" not in str(e.value)


def test_from_dict_round_trips_and_converts_json_types():
    cfg = tiny_config(loss=LossConfig(pose=math.inf), onet_checkpoint="x.safetensors")
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
    cfg = from_dict(TrainConfig, {"lr": 1, "model": {"dilations": [1, 2], "depth_offset": 7}})
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float) and cfg.model.dilations == (1, 2)
    assert isinstance(cfg.model.depth_offset, float)


def test_cli_help_and_choices_come_from_the_config_fields():
    from kpn_core.config import ONET_MODES, TRAIN_PRECISIONS

    sub = build_parser()._subparsers._group_actions[0].choices["train"]
    actions = {a.dest: a for a in sub._actions}
    assert tuple(actions["onet_mode"].choices) == ONET_MODES and tuple(actions["precision"].choices) == TRAIN_PRECISIONS
    assert actions["lr"].help.startswith("Adam learning rate (the whole run with --lr-schedule constant")
    assert actions["model__num_keypoints"].help.startswith("number of keypoints N")


def test_cli_errors_name_the_culprit(tiny, tmp_path, capsys):
    assert kpn_main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "nope: not a dataset directory" in capsys.readouterr().err
    bare = write_tiny_dataset(tmp_path / "bare", landmarks=0)
    assert kpn_main(["train", "--data", str(bare), "--out", str(tmp_path / "r"), "--supervised"]) == 2
    assert "has no landmarks" in capsys.readouterr().err
    assert (
        kpn_main(["train", "--data", str(tiny), "--out", str(tmp_path / "r"), "--supervised", "--keypoints", "5"]) == 2
    )
    assert "4 landmarks" in capsys.readouterr().err
    assert kpn_main(["train", "--data", str(tiny), "--out", str(tmp_path / "r"), "--onet-mode", "pretrained"]) == 2
    assert "onet_checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing written on a refused start


def test_cli_trains_and_resumes(tiny, tmp_path, capsys):
    args = ["train", "--data", str(tiny), "--out", str(tmp_path / "r"), *TINY_FLAGS, "--batch", "2", "--steps", "4",
            "--workers", "0", "--no-progress", "--device", "cpu", "--threads", "1"]  # fmt: skip
    assert kpn_main(args + ["--until-step", "2"]) == 0
    assert "(step 2)" in capsys.readouterr().out
    # the run's data need not be named again: its state recorded the folder
    assert kpn_main(["train", "--out", str(tmp_path / "r"), "--resume", "--no-progress", "--threads", "1"]) == 0
    assert "(step 4)" in capsys.readouterr().out
    assert kpn_main(["train", "--out", str(tmp_path / "new"), *TINY_FLAGS, "--no-progress"]) == 2
    assert "--data" in capsys.readouterr().err and not (tmp_path / "new").exists()


def test_resume_finds_the_runs_own_data_or_names_what_is_gone(tiny, tmp_path):
    """Resumed without data folders, a run trains and validates on the ones it started on; if they
    have moved, it says which and that --data (or --val) is needed, and a folder given is used."""
    import shutil

    data, val = tmp_path / "data", tmp_path / "val"
    shutil.copytree(tiny, data)
    shutil.copytree(tiny, val)
    cfg = tiny_config(val_every=2, val_pairs=2)
    train(cfg, data, tmp_path / "run", val_dir=val, progress=False, threads=1, until_step=2)
    resumed = train(cfg, None, tmp_path / "run", resume=True, progress=False, threads=1, until_step=4)
    assert resumed.step == 4 and resumed.val["step"] == 4  # validated on the recorded val folder
    val.rename(tmp_path / "val-moved")
    with pytest.raises(FileNotFoundError, match=f"validated on {val}.*--val"):
        train(cfg, None, tmp_path / "run", resume=True, progress=False, threads=1)
    data.rename(tmp_path / "data-moved")
    with pytest.raises(FileNotFoundError, match=f"trained on {data}.*--data"):
        train(cfg, None, tmp_path / "run", resume=True, progress=False, threads=1)
    done = train(cfg, tmp_path / "data-moved", tmp_path / "run", val_dir=tmp_path / "val-moved", resume=True,
                 progress=False, threads=1)  # fmt: skip
    assert done.step == cfg.steps
    with pytest.raises(ValueError, match="needs its training data"):
        train(cfg, None, tmp_path / "fresh", progress=False, threads=1)
    assert not (tmp_path / "fresh").exists()  # refused before anything is written


# ----------------------------------------------------------------------------- learning


@pytest.fixture(scope="session")
def cars(tmp_path_factory) -> tuple[Path, Path]:
    """Procedural cars at 32 px: 40 training models, 20 held-out models from another seed.

    Rendered with PLAIN_LOOK (no domain randomisation), the data the learning test was calibrated on.
    """
    from kpn_core.render import PLAIN_LOOK, render_dataset

    root = tmp_path_factory.mktemp("cars")
    common = dict(category="car", size=32, backgrounds="none", progress=False, **PLAIN_LOOK)
    train_dir = render_dataset(root / "train", models=40, pairs_per_model=16, seed=1, **common)
    test_dir = render_dataset(root / "test", models=20, pairs_per_model=10, seed=1001, **common)
    return train_dir, test_dir


@pytest.mark.slow
def test_training_lowers_the_held_out_rotation_error(cars, tmp_path):
    """1000 unsupervised steps with the PAPER's loss weights (32 px, 16 channels) on 40 cars; held out: 20 others.

    Two things make the paper's objective learn on this budget (docs/results.md, issue 9): the
    pose loss averaged over 128 noise draws (the `small` preset's ``pose_draws``; the paper's single
    draw leaves the keypoints packed at the object's centre: 80-89 degrees after 1000 steps on
    three seeds), and procedural cars with the front/back cues of real cars. The keypoint network
    is fed the true orientation flag throughout; validation uses the O-Net's flag and no pose
    noise, as inference does.

    Calibration on this data (busy CPU, held-out median over 200 pairs at steps 800 / 1000):
    seed 0 87 -> 21 / 16, seed 1 86 -> 37 / 21, seed 2 86 -> 33 / 20. The assertion (seed 0): below
    30 degrees at step 1000 (the issue's bar) and the mean of steps 800 and 1000 below half the
    untrained figure. About 2 minutes on a quiet 2-core CPU.
    """
    train_dir, test_dir = cars
    cfg = dataclasses.replace(
        preset("small"),
        model=ModelConfig.small(image_size=32, channels=16, onet_channels=8, bn_momentum=0.01),
        flag_switch_fraction=1.0,
        flag_switch_accuracy=None,
        steps=1000,
        seed=0,
        num_workers=0,
        val_every=200,
        val_pairs=200,
        log_every=100,
        checkpoint_every=1000,
    )
    assert cfg.loss == LossConfig(pose_draws=128)  # the paper's weights, with the draws
    result = train(cfg, train_dir, tmp_path / "run", val_dir=test_dir, progress=False, threads=1)
    history = {v["step"]: v for v in result.val_history}
    assert sorted(history) == [0, 200, 400, 600, 800, 1000] and history[1000]["pairs"] == 200
    untrained = history[0]["median_deg"]
    late = float(np.mean([history[s]["median_deg"] for s in (800, 1000)]))
    assert history[1000]["median_deg"] < 30 and late < 0.5 * untrained, (untrained, late, history[1000])


def test_gradient_accumulation_averages_the_micro_batch_gradients(tiny):
    """train_step over [b1, b2] leaves the mean of the two batches' gradients (a loop oracle;
    BN statistics per micro-batch, one pose-noise stream per step)."""
    from kpn_core.data import PairDataset, to_device
    from kpn_core.model import KeypointNet, forward_pair
    from kpn_core.train_step import noise_generator, pair_loss, train_step

    cfg = tiny_config(onet_mode="none", accumulate=2, grad_clip=1e9)
    data = PairDataset(tiny, size=16)
    cpu = torch.device("cpu")
    b1 = to_device(torch.utils.data.default_collate([data[0], data[1]]), cpu, False)
    b2 = to_device(torch.utils.data.default_collate([data[2], data[3]]), cpu, False)

    def fresh():
        torch.manual_seed(0)
        model = KeypointNet(dataclasses.replace(cfg.model, use_onet=False)).train()
        return model, torch.optim.SGD(model.parameters(), lr=0.0)  # lr 0: read the gradients, keep the weights

    model, opt = fresh()
    out = train_step(model, opt, [b1, b2], 0, cfg)
    accumulated = {n: p.grad.clone() for n, p in model.named_parameters()}

    model, _ = fresh()
    gen = noise_generator(cfg.seed, 0, 0, cpu)
    losses = []
    for micro in (b1, b2):
        out_a, out_b = forward_pair(model, micro, uses_true_flag(0, cfg))
        total, _ = pair_loss(out_a, out_b, micro, cfg, gen)
        (total / 2).backward()
        losses.append(float(total.detach()))
    for n, g in model.named_parameters():
        torch.testing.assert_close(accumulated[n], g.grad, rtol=1e-5, atol=1e-7)
    assert float(out["loss"]) == pytest.approx(np.mean(losses), rel=1e-6)


def test_accumulate_run_resumes_exactly_and_counts_images(tiny, tmp_path):
    cfg = tiny_config(accumulate=2, steps=8, checkpoint_every=4)
    straight = train(cfg, tiny, tmp_path / "a", progress=False, threads=1)
    train(cfg, tiny, tmp_path / "b", progress=False, threads=1, until_step=4)
    resumed = train(cfg, tiny, tmp_path / "b", resume=True, progress=False, threads=1)
    assert straight.step == resumed.step == 8
    a, b = weights(tmp_path / "a"), weights(tmp_path / "b")
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("kind", ["points", "classifier"])
def test_onet_only_trains_the_orientation_network_alone(tiny, tmp_path, kind):
    model_cfg = dataclasses.replace(TINY_MODEL, onet_kind=kind, onet_widths=(4, 8))
    cfg = tiny_config(onet_only=True, steps=12, val_every=6, model=model_cfg)
    res = train(cfg, tiny, tmp_path / "onet", val_dir=tiny, progress=False, threads=1)
    torch.manual_seed(cfg.seed)
    from kpn_core.model import KeypointNet

    init = KeypointNet(model_cfg).state_dict()
    trained = weights(tmp_path / "onet")
    moved = {k for k in trained if not torch.equal(trained[k].float(), init[k].float())}
    assert moved and all(k.startswith("onet.") for k in moved), sorted(moved)[:5]
    assert {"onet_accuracy"} <= set(res.val) and "median_deg" not in res.val
    assert 0.0 <= res.val["onet_accuracy"] <= 1.0
    # its O-Net then serves a pretrained-O-Net run
    follow = tiny_config(onet_mode="pretrained", onet_checkpoint=str(res.model_path), steps=2, model=model_cfg)
    assert train(follow, tiny, tmp_path / "kp", progress=False, threads=1).step == 2
    # ... but not one with the other kind of O-Net
    other = dataclasses.replace(model_cfg, onet_kind="points" if kind == "classifier" else "classifier")
    wrong = tiny_config(onet_mode="pretrained", onet_checkpoint=str(res.model_path), steps=2, model=other)
    with pytest.raises(ValueError, match="is not this model's"):
        train(wrong, tiny, tmp_path / "kp2", progress=False, threads=1)
    with pytest.raises(ValueError, match="onet_only"):
        validate_config(tiny_config(onet_only=True, onet_mode="none"))


def test_flag_switch_waits_for_the_onet_accuracy():
    cfg = tiny_config(steps=100, flag_switch_fraction=0.2, flag_switch_accuracy=0.9)
    assert uses_true_flag(10, cfg) and uses_true_flag(50, cfg, switched_at=None)
    assert uses_true_flag(59, cfg, switched_at=60) and not uses_true_flag(60, cfg, switched_at=60)
    plain = tiny_config(steps=100, flag_switch_fraction=0.2)
    assert not uses_true_flag(50, plain)
    with pytest.raises(ValueError, match="flag_switch_accuracy"):
        validate_config(tiny_config(flag_switch_accuracy=0.3))


def test_finished_run_stores_a_keypoint_template(tiny, tmp_path):
    from kpn_core.object_pose import template_from_info

    res = train(tiny_config(), tiny, tmp_path / "run", progress=False, threads=1)
    _, info = load_model(res.model_path)
    t = template_from_info(info, TINY_MODEL.num_keypoints)
    assert t is not None and t.shape == (TINY_MODEL.num_keypoints, 3) and torch.isfinite(t).all()
    stopped = train(tiny_config(), tiny, tmp_path / "early", progress=False, threads=1, until_step=6)
    assert template_from_info(load_model(stopped.model_path)[1], TINY_MODEL.num_keypoints) is None
    # An O-Net-only stage from that model keeps its keypoint network, and so its template, to the bit.
    onet = dataclasses.replace(TINY_MODEL, onet_kind="classifier", onet_widths=(4,))
    cfg = tiny_config(onet_only=True, steps=4, model=onet, init_checkpoint=str(res.model_path))
    stage = train(cfg, tiny, tmp_path / "onet", progress=False, threads=1)
    assert torch.equal(template_from_info(load_model(stage.model_path)[1], TINY_MODEL.num_keypoints), t)


def test_augmented_training_composites_backgrounds_from_the_config(tiny_car_dataset, tmp_path, capsys):
    """--augment-backgrounds builds AugmentConfig's defaults with those photos, is saved, and trains."""
    from kpn_core.augment import AugmentConfig

    run = tmp_path / "aug"
    args = [
        "train",
        "--data",
        str(tiny_car_dataset),
        "--out",
        str(run),
        "--preset",
        "small",
        "--size",
        "16",
        "--channels",
        "4",
        "--onet-channels",
        "4",
        "--dilations",
        "1,2",
        "--keypoints",
        "12",
        "--steps",
        "2",
        "--batch",
        "2",
        "--workers",
        "0",
        "--threads",
        "1",
        "--no-progress",
        "--augment-backgrounds",
        "builtin",
    ]
    assert kpn_main(args) == 0
    cfg = read_run_config(run)
    assert cfg.augment == dataclasses.replace(AugmentConfig(), backgrounds="builtin")
    assert kpn_main([*args[:4], str(tmp_path / "x"), *args[5:], "--no-augment"]) == 2  # contradictory flags
    assert "contradict" in capsys.readouterr().err
