"""Training loop for KeypointNet, readable top to bottom.

One run lives in a directory ``RUN``::

    RUN/config.json         the resolved TrainConfig
    RUN/model.safetensors   latest weights; info = {train_config, step, val, ...}
    RUN/state.pt            weights + optimizer + step + RNG states, for --resume
    RUN/log.csv             one row per logged step (losses, throughput, validation)
    RUN/tb/                 TensorBoard events, when tensorboard is installed

Everything that makes a run reproducible is a function of the config and the step:
the data order of step s comes from (seed, epoch, position), the pose noise of step
s from (seed, rank, s), so a run killed after a checkpoint and resumed produces the
same weights as an uninterrupted one. Under ``torchrun`` (WORLD_SIZE > 1) the loop
runs DistributedDataParallel; only rank 0 logs and writes.

:func:`train_step` is one optimisation step on one batch, for the throughput
benchmark and anyone building their own loop.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader

from .checkpoint import load_initial_weights, load_pretrained_onet, save_model
from .config import TRAINABLE, TrainConfig, model_config_for, preset, to_dict, validate_config
from .data import PairBatchSampler, PairDataset, to_device
from .distributed import Dist, any_process, init_distributed
from .files import OutputLock, write_text
from .hardware import autocast_dtype, resolve_device
from .losses import orientation_term, supervised_loss, total_loss
from .metrics import flag_accuracy, onet_flag_accuracy, rotation_errors_deg, summarize_errors
from .model import KeypointNet, forward_pair
from .object_pose import template_from_views, template_to_info
from .run_files import (
    CONFIG_FILE,
    LOG_FILE,
    MODEL_FILE,
    STATE_FILE,
    CsvLog,
    check_resumable,
    load_run_state,
    read_run_config,
    save_run_state,
    set_rng_state,
    tensorboard_writer,
)

log = logging.getLogger(__name__)


def apply_trainable(model: KeypointNet, trainable: str) -> None:
    """Freeze the keypoint network's parameters that ``trainable`` leaves out (fine-tuning).

    ``all``: every keypoint-net parameter trains; ``heads``: only the keypoint and depth
    heads (the backbone is frozen and keeps its batch-norm statistics); ``bn``: only
    the batch-norm layers (their scales and shifts train, their statistics adapt).
    """
    if trainable not in TRAINABLE:
        raise ValueError(f"trainable must be one of {list(TRAINABLE)}, got {trainable!r}")
    if trainable == "heads":
        model.backbone.requires_grad_(False)
    elif trainable == "bn":
        for name, p in model.named_parameters():
            if not name.startswith("onet."):
                p.requires_grad_(False)
        for m in model.backbone.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.requires_grad_(True)


def set_train_mode(model: KeypointNet, cfg: TrainConfig) -> None:
    """model.train(), except that frozen parts (a pretrained O-Net, a frozen backbone) keep their BN statistics."""
    model.train()
    if cfg.onet_mode == "pretrained" and model.onet is not None:
        model.onet.eval()
    if cfg.trainable == "heads":
        model.backbone.eval()


def uses_true_flag(step: int, cfg: TrainConfig, switched_at: int | None = None) -> bool:
    """Whether step ``step`` feeds the ground-truth orientation flag to the keypoint net.

    Joint O-Net training feeds the true flag for the first ``flag_switch_fraction``
    of the steps and the O-Net's prediction afterwards (the reference code's
    annealed mix is rounded to 0/1, i.e. a hard switch). With
    ``flag_switch_accuracy`` set, the switch waits further, until the loop has seen
    the O-Net's running accuracy pass it (``switched_at``: the step it happened,
    None: not yet). A pretrained O-Net is used from the start; without an O-Net the
    flag channel is constant.
    """
    if cfg.onet_mode != "joint":
        return False
    if step < round(cfg.flag_switch_fraction * cfg.steps):
        return True
    return cfg.flag_switch_accuracy is not None and (switched_at is None or step < switched_at)


def forward_onet_pair(model: nn.Module, batch: dict[str, Tensor]) -> tuple[dict, dict]:
    """The O-Net alone on both views (``onet_only`` stage): dicts with ``onet_uv`` (B, 2, 2) float32."""
    net = model.module if hasattr(model, "module") else model
    images = torch.cat([batch["image_a"], batch["image_b"]])
    uv = net.onet(images)["uv"].float()
    B = batch["image_a"].shape[0]
    return {"onet_uv": uv[:B]}, {"onet_uv": uv[B:]}


def pair_loss(
    out_a: dict, out_b: dict, batch: dict, cfg: TrainConfig, generator: torch.Generator | None
) -> tuple[Tensor, dict[str, Tensor]]:
    """The run's objective: unsupervised (paper), supervised baseline, or the O-Net's alone."""
    train_onet = cfg.onet_mode == "joint"
    if cfg.onet_only:
        parts = {"orientation": orientation_term(out_a, out_b, batch, tuple(batch["image_a"].shape[-2:]))}
        return cfg.loss.orientation * parts["orientation"], parts
    if cfg.supervised:
        return supervised_loss(out_a, out_b, batch, cfg.loss, orientation=train_onet)
    return total_loss(out_a, out_b, batch, cfg.loss, generator=generator, orientation=train_onet)


def noise_generator(seed: int, rank: int, step: int, device: torch.device) -> torch.Generator:
    """The pose-noise generator of one step on one process: a pure function of its inputs."""
    g = torch.Generator(device=device)
    g.manual_seed((seed * 1_000_003 + rank) * 10_000_019 + step)
    return g


def train_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, Tensor] | list[dict[str, Tensor]],
    step: int,
    cfg: TrainConfig,
    amp_dtype: torch.dtype | None = None,
    rank: int = 0,
    true_flag: bool | None = None,
) -> dict[str, Tensor]:
    """One optimisation step: forward both views, loss, backward, clip, Adam.

    With a list of batches (gradient accumulation) the gradient is the mean of the
    micro-batches' gradients, as one batch of their total size would give (batch
    norm statistics stay per micro-batch). Under DDP only the last micro-batch
    all-reduces.

    Args:
        model: KeypointNet (or its DDP wrapper) in training mode.
        optimizer: over the trainable parameters.
        batch: a PairDataset batch already on the model's device, or a list of them.
        step: global step index (selects the flag source and the pose noise).
        cfg: the run's config.
        amp_dtype: autocast dtype for the network, or None for float32.
        rank: process rank (decorrelates the pose noise across processes).
        true_flag: feed the true orientation flag (None: :func:`uses_true_flag` of the step).
    Returns:
        detached scalars, means over the micro-batches: ``loss``, each loss part,
        ``onet_accuracy`` (when the O-Net ran) and ``grad_norm`` (before clipping).
    """
    batches = batch if isinstance(batch, list) else [batch]
    if true_flag is None:
        true_flag = uses_true_flag(step, cfg)
    device = batches[0]["image_a"].device
    generator = noise_generator(cfg.seed, rank, step, device)
    optimizer.zero_grad(set_to_none=True)
    sums: dict[str, Tensor] = {}
    for i, micro in enumerate(batches):
        last = i == len(batches) - 1
        sync = contextlib.nullcontext() if last or not hasattr(model, "no_sync") else model.no_sync()
        with sync:
            with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                if cfg.onet_only:
                    out_a, out_b = forward_onet_pair(model, micro)
                else:
                    out_a, out_b = forward_pair(model, micro, true_flag)
            try:
                total, parts = pair_loss(out_a, out_b, micro, cfg, generator)
            except torch.linalg.LinAlgError:  # the CPU SVD of Procrustes refuses non-finite keypoints
                raise FloatingPointError(f"non-finite keypoints at step {step}: the weights have diverged") from None
            (total / len(batches)).backward()
        if "onet_uv" in out_a:
            acc = flag_accuracy(out_a["onet_uv"], micro["flag_a"]) + flag_accuracy(out_b["onet_uv"], micro["flag_b"])
            parts = {**parts, "onet_accuracy": 0.5 * acc}
        for k, v in {"loss": total, **parts}.items():
            sums[k] = sums.get(k, 0.0) + v.detach() / len(batches)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    optimizer.step()
    return {**sums, "grad_norm": grad_norm.detach()}


@dataclass
class TrainResult:
    """What a finished (or stopped) run produced."""

    model_path: Path
    step: int
    val: dict[str, float] | None = None
    val_history: list[dict[str, float]] = field(default_factory=list)


def _loss_names(cfg: TrainConfig) -> list[str]:
    joint = cfg.onet_mode == "joint"
    if cfg.onet_only:
        return ["orientation"]
    if cfg.supervised:
        return ["landmarks"] + (["orientation"] if joint else [])
    return ["pose", "consistency", "separation", "silhouette", "variance"] + (["orientation"] if joint else [])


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
    data_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    val_dir: str | os.PathLike | None = None,
    resume: bool = False,
    device: str | torch.device = "auto",
    until_step: int | None = None,
    progress: bool = True,
    threads: int | None = None,
) -> TrainResult:
    """Train a KeypointNet on the pairs of a dataset.

    Args:
        cfg: the run's configuration.
        data_dir: a kpn dataset (kpn_core.dataset).
        out_dir: the run directory; it must not hold a run unless ``resume``.
        val_dir: optional held-out dataset: its median rotation error is logged
            every ``cfg.val_every`` steps (and at step 0) and stored with the model.
        resume: continue the run in ``out_dir`` from its last checkpoint, exactly.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (torchrun: the local rank's GPU).
        until_step: stop early after this step with a checkpoint, as if the job were
            killed there (time-sliced clusters); ``resume`` continues it.
        progress: show a tqdm bar (rank 0).
        threads: CPU threads for this process's PyTorch ops during the run (None: PyTorch's
            default, one per core). On a shared CPU, 1 avoids OpenMP threads spinning
            against other processes, which measured up to 10x slower here.
    Returns:
        the model path, the step reached and the validation figures.
    """
    validate_config(cfg)
    run = Path(out_dir)
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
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
        return _train(
            cfg, Path(data_dir), run, None if val_dir is None else Path(val_dir), resume, dev, ddp, until_step, progress
        )
    finally:
        if lock is not None:
            lock.release()
        torch.set_num_threads(old_threads)
        if owns_group:
            dist.destroy_process_group()


# What a run directory may hold besides the run's own files being (re)written.
RUN_ENTRIES = {CONFIG_FILE, LOG_FILE, MODEL_FILE, STATE_FILE, "tb"}


def validation_columns(v: dict[str, Any]) -> dict[str, float]:
    """log.csv columns of a validation summary."""
    names = {"median_deg": "val_median_deg", "mean_deg": "val_mean_deg", "onet_accuracy": "val_onet_accuracy"}
    return {col: v[key] for key, col in names.items() if key in v}


def describe_validation(v: dict[str, Any]) -> str:
    """One line for the log: the median rotation error and/or the O-Net's flag accuracy."""
    parts = []
    if "median_deg" in v:
        parts.append(f"median rotation error {v['median_deg']:.1f} deg")
    if "onet_accuracy" in v:
        parts.append(f"O-Net flag accuracy {100 * v['onet_accuracy']:.1f}%")
    return ", ".join(parts) or "no validation figures"


def dataset_facts(meta: dict) -> dict:
    """What a resumed run's data must share with the data it was started on."""
    return {
        "category": meta.get("category"),
        "source": meta.get("source"),
        "landmark_names": list(meta.get("landmark_names", [])),
    }


def _open_run(cfg: TrainConfig, run: Path, resume: bool, ddp: Dist) -> dict[str, Any] | None:
    """The saved state to resume from (None for a new run), after checking that it may be."""
    if not resume:
        if (run / STATE_FILE).exists() or (run / MODEL_FILE).exists():
            raise FileExistsError(f"{run} already holds a training run (resume it, or choose another output directory)")
        foreign = (
            sorted(p.name for p in run.iterdir() if p.name not in RUN_ENTRIES and not p.name.startswith("."))
            if run.is_dir()
            else []
        )
        if foreign:
            raise FileExistsError(
                f"{run} is a folder of other files ({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); "
                f"a run directory must be new or empty"
            )
        return None
    check_resumable(read_run_config(run), cfg, run)
    state = load_run_state(run)
    if state["world_size"] != ddp.world_size:
        raise ValueError(
            f"{run}: the run used {state['world_size']} processes; "
            f"resume it with the same number (got {ddp.world_size})"
        )
    return state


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


class _Window:
    """Loss parts summed over the steps since the last log row (tensors: no device sync per step)."""

    def __init__(self) -> None:
        self.sums: dict[str, Tensor] = {}
        self.steps, self.start = 0, time.perf_counter()

    def add(self, parts: dict[str, Tensor]) -> None:
        for k, v in parts.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.steps += 1

    def means(self) -> dict[str, float]:
        return {k: float(v) / self.steps for k, v in self.sums.items()}


class _Log:
    """Rank 0's outputs of a run: log.csv, TensorBoard and the progress bar (no-ops on other ranks)."""

    def __init__(self, cfg: TrainConfig, run: Path, ddp: Dist, start_step: int, resumed: bool, progress: bool):
        from tqdm import tqdm

        self.cfg, self.ddp = cfg, ddp
        self.csv = self.tb = self.last_val = None
        if ddp.is_main:
            run.mkdir(parents=True, exist_ok=True)
            if not resumed:
                write_text(run / CONFIG_FILE, json.dumps(to_dict(cfg), indent=2) + "\n")
            columns = ["step", "epoch", "elapsed_s", "images_per_s", "loss", *_loss_names(cfg), "grad_norm",
                       "true_flag", "onet_accuracy", "val_median_deg", "val_mean_deg", "val_onet_accuracy"]  # fmt: skip
            self.csv = CsvLog(run / LOG_FILE, columns, keep_until_step=start_step if resumed else None)
            self.tb = tensorboard_writer(run)
        self.bar = tqdm(total=cfg.steps, initial=start_step, desc="train", disable=not (progress and ddp.is_main),
                        dynamic_ncols=True)  # fmt: skip

    def row(self, row: dict[str, Any], val: dict[str, float] | None) -> None:
        """Append a log.csv row (and TensorBoard scalars); ``val``: this step's validation, if any."""
        if not self.ddp.is_main:
            return
        if val is not None:
            self.last_val = val
            row.update(validation_columns(val))
        self.csv.append(row)
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, float) and k != "elapsed_s":
                    self.tb.add_scalar(k, v, row["step"])

    def window(
        self, step: int, epoch: int, window: _Window, elapsed: float, val: dict[str, float] | None, true_flag: bool
    ) -> None:
        """The row and progress-bar figures of the log window that ends at ``step``."""
        means, seconds = window.means(), max(time.perf_counter() - window.start, 1e-9)
        images_per_s = 2 * self.cfg.batch_size * self.cfg.accumulate * self.ddp.world_size * window.steps / seconds
        true_flag = int(true_flag)
        self.row({"step": step, "epoch": epoch, "elapsed_s": elapsed, "images_per_s": images_per_s,
                  "true_flag": true_flag, **means}, val)  # fmt: skip
        postfix = {"loss": f"{means['loss']:.3f}"}
        if "pose" in means:
            postfix["pose"] = f"{math.degrees(means['pose']):.1f}deg"
        if self.last_val is not None and "median_deg" in self.last_val:
            postfix["val"] = f"{self.last_val['median_deg']:.1f}deg"
        self.bar.set_postfix(postfix)

    def close(self) -> None:
        self.bar.close()
        if self.tb is not None:
            self.tb.close()


def _train(
    cfg: TrainConfig,
    data_dir: Path,
    run: Path,
    val_dir: Path | None,
    resume: bool,
    dev: torch.device,
    ddp: Dist,
    until_step: int | None,
    progress: bool,
) -> TrainResult:
    state = _open_run(cfg, run, resume, ddp)
    train_data = PairDataset(data_dir, size=cfg.model.image_size, augment=cfg.augment, seed=cfg.seed)
    _check_data(train_data, cfg, str(data_dir))
    data_facts = dataset_facts(train_data.data.meta)
    if state is not None and state.get("data_facts") not in (None, data_facts):
        saved = state["data_facts"]
        diff = sorted(k for k in data_facts if saved.get(k) != data_facts[k])
        raise ValueError(
            f"{run}: the run was trained on other data ({', '.join(f'{k} {saved.get(k)!r}' for k in diff)}); "
            f"{data_dir} has {', '.join(f'{k} {data_facts[k]!r}' for k in diff)}: resume with the run's own dataset"
        )
    val_data = PairDataset(val_dir, size=cfg.model.image_size) if val_dir is not None else None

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
                        pin_memory=dev.type == "cuda", persistent_workers=False)  # fmt: skip

    out = _Log(cfg, run, ddp, start_step, resumed=state is not None, progress=progress)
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
    window, t0 = _Window(), time.perf_counter() - elapsed0
    step, model_path = start_step, run / MODEL_FILE
    batches = iter(loader)
    while step < stop:
        micro = [to_device(next(batches), dev, cfg.channels_last) for _ in range(cfg.accumulate)]
        true_flag = uses_true_flag(step, cfg, switched_at)
        parts = train_step(net, optimizer, micro, step, cfg, amp, ddp.rank, true_flag)
        if "onet_accuracy" in parts:  # a tensor: no device sync in the hot path
            onet_acc_ema = 0.98 * onet_acc_ema + 0.02 * parts["onet_accuracy"]
        window.add(parts)
        step += 1
        out.bar.update(1)
        validating = val_data is not None and step % cfg.val_every == 0
        if step % cfg.log_every == 0 or validating or step == stop:
            # The end of a log window, on every process alike. The loss is checked here, not
            # per step (no device sync in the hot path), and by all processes together: one
            # that stopped alone would leave the others waiting in the next all_reduce.
            if any_process(not math.isfinite(window.means()["loss"]), dev):
                raise FloatingPointError(
                    f"non-finite training loss between steps {step - window.steps} and {step}; "
                    f"the last checkpoint in {run} is from before (resume, or lower --lr)"
                )
            val = validate(step) if validating or step == stop else None
            epoch = (step * cfg.accumulate - 1) // sampler.per_epoch
            out.window(step, epoch, window, time.perf_counter() - t0, val, true_flag)
            window = _Window()
            if (
                cfg.onet_mode == "joint"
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
        if ddp.is_main and (step % cfg.checkpoint_every == 0 or step == stop):
            extra = {"elapsed_s": time.perf_counter() - t0, "val_history": val_history, "world_size": ddp.world_size,
                     "data_facts": data_facts, "flag_switched_at": switched_at,
                     "onet_accuracy_ema": float(onet_acc_ema)}  # fmt: skip
            save_run_state(run, model, optimizer, step, extra)
            info = {"train_config": to_dict(cfg), "step": step, "val": val_history[-1] if val_history else None,
                    "world_size": ddp.world_size, "data": str(data_dir)}  # fmt: skip
            if step == cfg.steps and train_data.canonical and not cfg.onet_only:
                # the finished model's keypoint template, for object poses from one view (kpn_core.object_pose)
                info.update(template_to_info(template_from_views(model, train_data.data, device=dev)))
                set_train_mode(model, cfg)
            model_path = save_model(run / MODEL_FILE, model, info)
    out.close()
    v = val_history[-1] if val_history else None
    if ddp.is_main:
        held_out = f"; held-out {describe_validation(v)}" if v else ""
        log.info("stopped at step %d%s", step, held_out)
    return TrainResult(model_path, step, v, list(val_history))


__all__ = [
    "train",
    "train_step",
    "pair_loss",
    "uses_true_flag",
    "flag_accuracy",
    "describe_validation",
    "TrainResult",
    # where they live now, re-exported for existing callers
    "preset",
    "validate_config",
    "read_run_config",
]
