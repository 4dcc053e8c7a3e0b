"""Training loop for KeypointNet, readable top to bottom.

One run lives in a directory ``RUN``::

    RUN/config.json         the resolved TrainConfig
    RUN/model.safetensors   latest weights; info = {train_config, step, val, category, intrinsics, ...}
    RUN/state.pt            weights + optimizer + step + RNG states, for --resume
    RUN/log.csv             one row per logged step (losses, throughput, validation)
    RUN/tb/                 TensorBoard events, when tensorboard is installed

Everything that makes a run reproducible is a function of the config and the step:
the data order of step s comes from (seed, epoch, position), the pose noise of step
s from (seed, rank, s), so a run killed after a checkpoint and resumed produces the
same weights as an uninterrupted one. Under ``torchrun`` (WORLD_SIZE > 1) the loop
runs DistributedDataParallel; only rank 0 logs and writes.

:func:`kpn_core.train_step.train_step` is one optimisation step on one batch, for the
throughput benchmark and anyone building their own loop; kpn_core.train_log writes what a
run reports and kpn_core.run_files its files.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from .checkpoint import load_initial_weights, load_pretrained_onet, save_model
from .config import TrainConfig, model_config_for, preset, to_dict, validate_config
from .data import PairBatchSampler, PairDataset, to_device
from .distributed import Dist, any_process, init_distributed
from .errors import ignore_stop_signals, stop_between_steps
from .eval import median_intrinsics
from .files import OutputLock
from .hardware import autocast_dtype, resolve_device
from .metrics import onet_flag_accuracy, rotation_errors_deg, summarize_errors
from .model import KeypointNet
from .object_pose import template_from_views, template_to_info
from .run_files import (
    MODEL_FILE,
    dataset_facts,
    open_run,
    read_run_config,
    resumed_data,
    save_run_state,
    set_rng_state,
)
from .train_log import LogWindow, RunLog, describe_validation
from .train_step import apply_trainable, learning_rate, set_train_mode, train_step, uses_true_flag

log = logging.getLogger(__name__)


@dataclass
class TrainResult:
    """What a finished (or stopped) run produced."""

    model_path: Path
    step: int
    val: dict[str, float] | None = None
    val_history: list[dict[str, float]] = field(default_factory=list)


def _check_data(data: PairDataset, cfg: TrainConfig, where: str) -> None:
    if cfg.supervised:
        n = len(data.data.landmark_names)
        if n == 0:
            raise ValueError(f"{where}: the dataset has no landmarks, but supervised training needs them")
        if n != cfg.model.num_keypoints:
            raise ValueError(
                f"{where}: the dataset has {n} landmarks; supervised training needs num_keypoints = {n} "
                f"(got {cfg.model.num_keypoints})"
            )
    if (cfg.onet_mode == "joint" or cfg.onet_only) and not data.canonical:
        raise ValueError(
            f"{where}: training the O-Net needs rendered data in a canonical object frame "
            f"(source 'render'); use onet_mode 'pretrained' or 'none'"
        )


def train(
    cfg: TrainConfig,
    data_dir: str | os.PathLike | None,
    out_dir: str | os.PathLike,
    val_dir: str | os.PathLike | None = None,
    resume: bool = False,
    device: str | torch.device = "auto",
    until_step: int | None = None,
    progress: bool = True,
    threads: int | None = None,
    model_info: dict | None = None,
) -> TrainResult:
    """Train a KeypointNet on the pairs of a dataset.

    Args:
        cfg: the run's configuration.
        data_dir: a kpn dataset (kpn_core.dataset); None when resuming: the one the run
            was started on (its absolute path is saved with every checkpoint).
        out_dir: the run directory; it must not hold a run unless ``resume``.
        val_dir: optional held-out dataset: its median rotation error is logged
            every ``cfg.val_every`` steps (and at step 0) and stored with the model.
            Resuming without it, the run's own (if it had one).
        resume: continue the run in ``out_dir`` from its last checkpoint, exactly.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (torchrun: the local rank's GPU).
        until_step: stop early after this step with a checkpoint, as if the job were
            killed there (time-sliced clusters); ``resume`` continues it.
        progress: show a tqdm bar (rank 0).
        threads: CPU threads for this process's PyTorch ops during the run (None: PyTorch's
            default, one per core). On a shared CPU, 1 avoids OpenMP threads spinning
            against other processes, which measured up to 10x slower here.
        model_info: extra keys for the info of every model file the run saves (JSON values;
            e.g. the fine-tuning camera, kpn_core.finetune).
    Returns:
        the model path, the step reached and the validation figures.
    """
    validate_config(cfg)
    run = Path(out_dir)
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    if data_dir is None and not resume:
        raise ValueError("train: a new run needs its training data (data_dir)")
    if until_step is not None and until_step < 1:
        raise ValueError(f"until_step must be at least 1 (the step to stop after), got {until_step}")
    ddp, owns_group = init_distributed(dev)
    if dev.type == "cuda" and ddp.world_size > 1:
        dev = torch.device("cuda", ddp.local_rank)
    old_threads = torch.get_num_threads()
    lock = None
    try:
        if ddp.is_main:  # one process writes a run directory at a time: two runs would mix their files
            run.parent.mkdir(parents=True, exist_ok=True)
            lock = OutputLock(run, "training run")
        if threads is not None:
            torch.set_num_threads(threads)
        data = None if data_dir is None else Path(data_dir)
        val = None if val_dir is None else Path(val_dir)
        return _train(cfg, data, run, val, resume, dev, ddp, until_step, progress, model_info or {})
    finally:
        if lock is not None:
            lock.release()
        torch.set_num_threads(old_threads)
        if owns_group:
            dist.destroy_process_group()


def _build_model(cfg: TrainConfig, dev: torch.device) -> tuple[KeypointNet, torch.optim.Optimizer]:
    """The network (initial, fine-tuning or pretrained-O-Net weights) and Adam over its trainable parameters."""
    torch.manual_seed(cfg.seed)  # weight initialisation
    model = KeypointNet(model_config_for(cfg))
    if cfg.init_checkpoint:
        load_initial_weights(model, cfg.init_checkpoint)
    if cfg.onet_mode == "pretrained":
        load_pretrained_onet(model, cfg.onet_checkpoint)
    apply_trainable(model, cfg.trainable)
    model.to(dev)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    if cfg.onet_only:  # the keypoint network is not trained (nor run) in this stage
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith("onet."))
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr, betas=(0.9, 0.999))
    return model, optimizer


def _train(
    cfg: TrainConfig,
    data_dir: Path | None,
    run: Path,
    val_dir: Path | None,
    resume: bool,
    dev: torch.device,
    ddp: Dist,
    until_step: int | None,
    progress: bool,
    model_info: dict,
) -> TrainResult:
    state = open_run(cfg, run, resume, ddp)
    if state is not None:  # the data not named: the run's own
        data_dir, val_dir = resumed_data(state, run, data_dir, val_dir)
    train_data = PairDataset(data_dir, size=cfg.model.image_size, augment=cfg.augment, seed=cfg.seed)
    _check_data(train_data, cfg, str(data_dir))
    data_facts = dataset_facts(train_data.data.meta)
    # where the data are, saved with every checkpoint so that a resume need not be told (run_files.resumed_data)
    data_record = {"data_dir": str(data_dir.resolve()), "val_dir": None if val_dir is None else str(val_dir.resolve())}
    if state is not None and state.get("data_facts") not in (None, data_facts):
        saved = state["data_facts"]
        diff = sorted(k for k in data_facts if saved.get(k) != data_facts[k])
        raise ValueError(
            f"{run}: the run was trained on other data ({', '.join(f'{k} {saved.get(k)!r}' for k in diff)}); "
            f"{data_dir} has {', '.join(f'{k} {data_facts[k]!r}' for k in diff)}: resume with the run's own dataset"
        )
    val_data = PairDataset(val_dir, size=cfg.model.image_size) if val_dir is not None else None
    # what the model is of and the lens it judges distance under (the Detector moves its depths from this one)
    data_info = {"category": data_facts["category"],
                 "intrinsics": np.round(median_intrinsics(train_data.data, cfg.model.image_size), 6).tolist()}

    model, optimizer = _build_model(cfg, dev)
    start_step, elapsed0, val_history = 0, 0.0, []
    switched_at, onet_acc_ema = None, 0.5  # flag switch (joint mode) and the O-Net's running training accuracy
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_step, elapsed0, val_history = state["step"], state["elapsed_s"], list(state["val_history"])
        switched_at, onet_acc_ema = state.get("flag_switched_at"), state.get("onet_accuracy_ema", 0.5)
        set_rng_state(state["rng"])
        log.info("resuming %s at step %d", run, start_step)
    net: nn.Module = model
    if ddp.world_size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    set_train_mode(model, cfg)
    amp = autocast_dtype(cfg.precision, dev)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    # one step = cfg.accumulate micro-batches of cfg.batch_size pairs
    sampler = PairBatchSampler(
        len(train_data), cfg.batch_size, cfg.seed, ddp.rank, ddp.world_size, start_step * cfg.accumulate
    )
    loader = DataLoader(train_data, batch_sampler=sampler, num_workers=cfg.num_workers,
                        pin_memory=dev.type == "cuda", persistent_workers=False,
                        worker_init_fn=ignore_stop_signals)  # a stop request is the main process's  # fmt: skip

    out = RunLog(cfg, run, ddp, start_step, resumed=state is not None, progress=progress)
    log.info("training %s: %d pairs, %d steps of %d x %d process(es), %s, autocast %s",
             run, len(train_data), cfg.steps, cfg.batch_size, ddp.world_size, dev, amp or "off")  # fmt: skip

    def validate(step: int) -> dict[str, float] | None:  # rank 0 only: the others wait in the next all_reduce
        if val_data is None or not ddp.is_main:
            return None
        summary: dict[str, Any] = {"step": step}
        if not cfg.onet_only:
            summary.update(summarize_errors(rotation_errors_deg(model, val_data, dev, cfg.val_pairs)))
        acc = onet_flag_accuracy(model, val_data, dev, cfg.val_pairs)
        if acc is not None:
            summary["onet_accuracy"] = acc
        set_train_mode(model, cfg)  # a frozen O-Net stays in eval mode
        val_history.append(summary)
        return summary

    stop = min(cfg.steps, until_step) if until_step is not None else cfg.steps
    if start_step == 0 and (v := validate(0)) is not None:
        log.info("step 0 (untrained): %s", describe_validation(v))
        out.row({"step": 0}, v)
    window, t0 = LogWindow(), time.perf_counter() - elapsed0
    step, model_path = start_step, run / MODEL_FILE

    def checkpoint(step: int) -> Path:
        extra = {"elapsed_s": time.perf_counter() - t0, "val_history": val_history, "world_size": ddp.world_size,
                 "data_facts": data_facts, "flag_switched_at": switched_at, **data_record,
                 "onet_accuracy_ema": float(onet_acc_ema)}  # fmt: skip
        save_run_state(run, model, optimizer, step, extra)
        info = {"train_config": to_dict(cfg), "step": step, "val": val_history[-1] if val_history else None,
                "world_size": ddp.world_size, "data": str(data_dir), **data_info, **model_info}  # fmt: skip
        if step == cfg.steps and train_data.canonical and (not cfg.onet_only or cfg.init_checkpoint):
            # the finished model's keypoint template, for object poses from one view (kpn_core.object_pose);
            # an O-Net-only stage keeps its start's keypoint network, whose template this is
            info.update(template_to_info(template_from_views(model, train_data.data, device=dev)))
            set_train_mode(model, cfg)
        return save_model(run / MODEL_FILE, model, info)

    # Ctrl-C or SIGTERM: finish the step, save it, then end as the signal would have (130 / 143).
    # One process checks after every step; several agree at the end of each log window.
    with stop_between_steps(log.warning) as stop_request:
        batches = iter(loader)
        while step < stop:
            micro = [to_device(next(batches), dev, cfg.channels_last) for _ in range(cfg.accumulate)]
            true_flag = uses_true_flag(step, cfg, switched_at)
            for group in optimizer.param_groups:  # a function of the step: a resumed run follows the same schedule
                group["lr"] = learning_rate(step, cfg)
            parts = train_step(net, optimizer, micro, step, cfg, amp, ddp.rank, true_flag)
            if "onet_accuracy" in parts:  # a tensor: no device sync in the hot path
                onet_acc_ema = 0.98 * onet_acc_ema + 0.02 * parts["onet_accuracy"]
            window.add(parts)
            step += 1
            out.bar.update(1)
            validating = val_data is not None and step % cfg.val_every == 0
            window_ended = step % cfg.log_every == 0 or validating or step == stop
            epoch = (step * cfg.accumulate - 1) // sampler.per_epoch
            if window_ended:
                # The end of a log window, on every process alike. The loss is checked here, not
                # per step (no device sync in the hot path), and by all processes together: one
                # that stopped alone would leave the others waiting in the next all_reduce.
                if any_process(not math.isfinite(window.means()["loss"]), dev):
                    raise FloatingPointError(
                        f"non-finite training loss between steps {step - window.steps} and {step}; "
                        f"the last checkpoint in {run} is from before (resume, or lower --lr)"
                    )
                val = validate(step) if validating or step == stop else None
                out.window(step, epoch, window, time.perf_counter() - t0, val, true_flag)
                window = LogWindow()
                if (
                    cfg.onet_mode == "joint"
                    and not cfg.onet_only  # no keypoint network is trained to switch
                    and switched_at is None
                    and cfg.flag_switch_accuracy is not None
                    and step >= round(cfg.flag_switch_fraction * cfg.steps)
                    # every process evaluates this at the same step; any one's accuracy passing switches all
                    and any_process(float(onet_acc_ema) >= cfg.flag_switch_accuracy, dev)
                ):
                    switched_at = step
                    log.info(
                        "step %d: O-Net running accuracy %.1f%%; the keypoint net gets its flag from now on",
                        step,
                        100 * float(onet_acc_ema),
                    )
            if step == stop:  # finished anyway
                stopping = False
            elif ddp.world_size == 1:
                stopping = stop_request.requested
            else:
                stopping = window_ended and any_process(stop_request.requested, dev)
            if stopping and window.steps:  # the log holds every step the checkpoint holds
                out.window(step, epoch, window, time.perf_counter() - t0, None, true_flag)
                window = LogWindow()
            if ddp.is_main and (step % cfg.checkpoint_every == 0 or step == stop or stopping):
                model_path = checkpoint(step)
            if stopping:
                out.close()
                log.warning("stopped at step %d, saved: --resume continues from there", step)
                stop_request.raise_now()
    out.close()
    v = val_history[-1] if val_history else None
    if ddp.is_main:
        held_out = f"; held-out {describe_validation(v)}" if v else ""
        log.info("stopped at step %d%s", step, held_out)
    return TrainResult(model_path, step, v, list(val_history))


__all__ = [
    "train",
    "TrainResult",
    # where they live now, re-exported for existing callers
    "preset",
    "validate_config",
    "read_run_config",
]
