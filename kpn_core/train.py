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

import csv
import dataclasses
import json
import logging
import math
import os
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Sampler

from .checkpoint import load_model, save_model
from .config import ModelConfig, TrainConfig, from_dict, to_dict
from .data import PairDataset
from .files import atomic_write, write_text
from .geometry import procrustes, rotation_distance, unproject
from .losses import supervised_loss, total_loss
from .model import KeypointNet

log = logging.getLogger(__name__)

ONET_MODES = ("joint", "pretrained", "none")
PRECISIONS = ("auto", "fp32", "bf16")
# Fields that may differ between a run and its resumption: they do not change the maths.
RESUMABLE_CHANGES = frozenset({"steps", "num_workers", "log_every", "checkpoint_every", "val_every", "val_pairs"})

MODEL_FILE = "model.safetensors"
STATE_FILE = "state.pt"
CONFIG_FILE = "config.json"
LOG_FILE = "log.csv"


# ----------------------------------------------------------------------------- configuration


def preset(name: str) -> TrainConfig:
    """Named starting points: ``paper`` (the authors' setup) and ``small`` (a CPU run).

    ``small`` is the small network at 64 px with batch 8 and 3000 steps. Its batch
    norm averages over about 100 steps (momentum 0.01) instead of the paper's 1000:
    a short run would otherwise evaluate with running statistics that have not yet
    moved from their initial values.
    """
    if name == "paper":
        return TrainConfig()
    if name == "small":
        return TrainConfig(
            model=ModelConfig.small(bn_momentum=0.01),
            steps=3000,
            batch_size=8,
            log_every=25,
            checkpoint_every=250,
            val_every=250,
            val_pairs=128,
            flag_switch_fraction=0.3,
        )
    raise ValueError(f"unknown preset {name!r}; choose 'paper' or 'small'")


def validate_config(cfg: TrainConfig) -> None:
    """Raise ValueError naming the first inconsistent setting."""
    if cfg.onet_mode not in ONET_MODES:
        raise ValueError(f"onet_mode must be one of {list(ONET_MODES)}, got {cfg.onet_mode!r}")
    if cfg.onet_mode == "pretrained" and not cfg.onet_checkpoint:
        raise ValueError("onet_mode 'pretrained' needs onet_checkpoint (a model file whose O-Net is loaded and frozen)")
    if cfg.precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {cfg.precision!r}")
    for name in ("steps", "batch_size", "log_every", "checkpoint_every", "val_every", "val_pairs"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if not (cfg.lr > 0 and cfg.grad_clip > 0):
        raise ValueError(f"lr and grad_clip must be positive, got lr={cfg.lr}, grad_clip={cfg.grad_clip}")
    if not 0.0 <= cfg.flag_switch_fraction <= 1.0:
        raise ValueError(f"flag_switch_fraction must be in [0, 1], got {cfg.flag_switch_fraction}")
    if cfg.num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {cfg.num_workers}")
    if not cfg.supervised and cfg.model.num_keypoints < 3:
        raise ValueError(f"the pose loss needs at least 3 keypoints, got num_keypoints={cfg.model.num_keypoints}")


def model_config_for(cfg: TrainConfig) -> ModelConfig:
    """The network of a run: the O-Net exists unless ``onet_mode`` is ``none``."""
    return dataclasses.replace(cfg.model, use_onet=cfg.onet_mode != "none")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` picks CUDA when available; asking for CUDA without one is an error."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested, but PyTorch sees no CUDA GPU (use --device cpu)")
    return dev


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for a precision setting, or None for plain float32.

    ``auto`` uses bfloat16 where the hardware computes it natively: CUDA GPUs with
    bf16 support, and CPUs whose oneDNN has bf16 kernels (AVX512-BF16 / AMX), where
    it is several times faster (docs/training.md). Elsewhere it is float32.
    """
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    try:
        native = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    except (AttributeError, RuntimeError):  # a build without oneDNN
        native = False
    return torch.bfloat16 if native else None


# ----------------------------------------------------------------------------- model and O-Net


def load_pretrained_onet(model: KeypointNet, path: str | os.PathLike) -> None:
    """Copy the O-Net weights of a model file into ``model`` and freeze them.

    Raises:
        ValueError: the file has no O-Net or one of another width/depth.
    """
    source, _ = load_model(path)
    if source.onet is None or model.onet is None:
        raise ValueError(f"{path}: model file has no orientation network to load")
    try:
        model.onet.load_state_dict(source.onet.state_dict())
    except RuntimeError:
        raise ValueError(
            f"{path}: its O-Net (channels {source.cfg.onet_channels}, dilations {list(source.cfg.dilations)}) does not "
            f"match this run's (channels {model.cfg.onet_channels}, dilations {list(model.cfg.dilations)})"
        ) from None
    model.onet.requires_grad_(False)


def load_initial_weights(model: KeypointNet, path: str | os.PathLike) -> None:
    """Start from the weights of a model file (fine-tuning).

    Raises:
        ValueError: the file's network has another shape than this run's.
    """
    source, _ = load_model(path)
    if source.cfg != model.cfg:
        theirs, ours = to_dict(source.cfg), to_dict(model.cfg)
        diff = sorted(k for k in ours if theirs.get(k) != ours[k])
        raise ValueError(f"{path}: its network differs from this run's in {', '.join(diff)}")
    model.load_state_dict(source.state_dict())


def set_train_mode(model: KeypointNet, cfg: TrainConfig) -> None:
    """model.train(), except that a frozen O-Net keeps its batch-norm statistics."""
    model.train()
    if cfg.onet_mode == "pretrained" and model.onet is not None:
        model.onet.eval()


def uses_true_flag(step: int, cfg: TrainConfig) -> bool:
    """Whether step ``step`` feeds the ground-truth orientation flag to the keypoint net.

    Joint O-Net training feeds the true flag for the first ``flag_switch_fraction``
    of the steps and the O-Net's prediction afterwards (the reference code's
    annealed mix is rounded to 0/1, i.e. a hard switch). A pretrained O-Net is used
    from the start; without an O-Net the flag channel is constant.
    """
    return cfg.onet_mode == "joint" and step < round(cfg.flag_switch_fraction * cfg.steps)


# ----------------------------------------------------------------------------- one step


def forward_pair(model: nn.Module, batch: dict[str, Tensor], true_flag: bool) -> tuple[dict, dict]:
    """Run both views of a batch through the network in one call.

    One forward of 2B images (rather than two of B) halves the kernel launches and
    keeps DistributedDataParallel to one forward per backward. Outputs are cast to
    float32 so that the losses never see autocast's bf16.

    Returns:
        (out_a, out_b): KeypointNet output dicts with batch size B each.
    """
    images = torch.cat([batch["image_a"], batch["image_b"]])
    flag = torch.cat([batch["flag_a"], batch["flag_b"]]) if true_flag else None
    out = model(images, flag)
    B = batch["image_a"].shape[0]
    out = {k: v.float() for k, v in out.items()}
    return {k: v[:B] for k, v in out.items()}, {k: v[B:] for k, v in out.items()}


def pair_loss(
    out_a: dict, out_b: dict, batch: dict, cfg: TrainConfig, generator: torch.Generator | None
) -> tuple[Tensor, dict[str, Tensor]]:
    """The run's objective: unsupervised (paper) or supervised baseline."""
    train_onet = cfg.onet_mode == "joint"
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
    batch: dict[str, Tensor],
    step: int,
    cfg: TrainConfig,
    amp_dtype: torch.dtype | None = None,
    rank: int = 0,
) -> dict[str, Tensor]:
    """One optimisation step: forward both views, loss, backward, clip, Adam.

    Args:
        model: KeypointNet (or its DDP wrapper) in training mode.
        optimizer: over the trainable parameters.
        batch: a PairDataset batch already on the model's device.
        step: global step index (selects the flag source and the pose noise).
        cfg: the run's config.
        amp_dtype: autocast dtype for the network, or None for float32.
        rank: process rank (decorrelates the pose noise across processes).
    Returns:
        detached scalars: ``loss``, each loss part and ``grad_norm`` (before clipping).
    """
    device = batch["image_a"].device
    with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
        out_a, out_b = forward_pair(model, batch, uses_true_flag(step, cfg))
    total, parts = pair_loss(out_a, out_b, batch, cfg, noise_generator(cfg.seed, rank, step, device))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    optimizer.step()
    return {"loss": total.detach(), **{k: v.detach() for k, v in parts.items()}, "grad_norm": grad_norm.detach()}


def to_device(batch: dict[str, Tensor], device: torch.device, channels_last: bool) -> dict[str, Tensor]:
    """Move a batch to ``device``; images in NHWC memory order when asked."""
    out = {}
    for k, v in batch.items():
        v = v.to(device, non_blocking=True)
        if channels_last and v.ndim == 4:
            v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


# ----------------------------------------------------------------------------- data order


class PairBatchSampler(Sampler[list[int]]):
    """Endless, deterministic batches of pair indices for one process.

    Epoch e is a permutation of all pairs drawn from ``seed + e``; process ``rank``
    of ``world_size`` takes every world_size-th index of it, and the tail that does
    not fill a batch on every process is dropped, so all processes take the same
    number of steps per epoch. Step s is batch ``s % per_epoch`` of epoch
    ``s // per_epoch``: starting at ``start_step`` reproduces a resumed run exactly.
    """

    def __init__(
        self, num_pairs: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1, start_step: int = 0
    ):
        self.per_epoch = num_pairs // (batch_size * world_size)
        if self.per_epoch == 0:
            raise ValueError(
                f"the dataset has {num_pairs} pairs, fewer than one batch ({batch_size}) per process x {world_size}"
            )
        self.num_pairs, self.batch_size, self.seed = num_pairs, batch_size, seed
        self.rank, self.world_size, self.start_step = rank, world_size, start_step

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """This process's batches of one epoch."""
        g = torch.Generator().manual_seed(self.seed + epoch)
        perm = torch.randperm(self.num_pairs, generator=g).tolist()
        mine = perm[self.rank :: self.world_size]
        B = self.batch_size
        return [mine[i * B : (i + 1) * B] for i in range(self.per_epoch)]

    def __iter__(self) -> Iterator[list[int]]:
        epoch, position = divmod(self.start_step, self.per_epoch)
        while True:
            batches = self.epoch_batches(epoch)
            yield from batches[position:]
            epoch, position = epoch + 1, 0


# ----------------------------------------------------------------------------- validation


@torch.no_grad()
def rotation_errors_deg(
    model: KeypointNet, data: PairDataset, device: torch.device, max_pairs: int | None = None, batch_size: int = 16
) -> Tensor:
    """Relative-rotation error of the predicted keypoints on pairs of a dataset.

    The network runs in eval mode as at inference: the flag comes from its O-Net
    (constant without one). Each pair's rotation is the Procrustes fit of the two
    3D keypoint sets, without pose noise; the error is its geodesic distance to the
    true relative rotation.

    Args:
        model: the network (unwrapped, not DDP).
        data: pairs to evaluate; ``max_pairs`` evenly spaced ones when given.
    Returns:
        (P,) errors in degrees, float64.
    """
    was_training = model.training
    model.eval()
    n = len(data)
    idx = (
        list(range(n))
        if max_pairs is None or max_pairs >= n
        else torch.linspace(0, n - 1, max_pairs).round().long().tolist()
    )
    errors = []
    loader = DataLoader(torch.utils.data.Subset(data, idx), batch_size=batch_size, shuffle=False)
    for batch in loader:
        batch = to_device(batch, device, channels_last=False)
        out_a, out_b = forward_pair(model, batch, true_flag=False)
        p_a = unproject(out_a["uv"], out_a["z"], batch["K_a"]).double()
        p_b = unproject(out_b["uv"], out_b["z"], batch["K_b"]).double()
        R_hat = procrustes(p_a, p_b)[:, :3, :3]
        errors.append(torch.rad2deg(rotation_distance(R_hat, batch["T_b_a"][:, :3, :3].double())).cpu())
    model.train(was_training)
    return torch.cat(errors)


def summarize_errors(errors_deg: Tensor) -> dict[str, float]:
    """``{"pairs", "mean_deg", "median_deg"}`` of a set of rotation errors."""
    return {
        "pairs": int(errors_deg.numel()),
        "mean_deg": float(errors_deg.mean()),
        "median_deg": float(errors_deg.median()),
    }


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Dist:
    """Where this process sits in a torchrun job (world_size 1 without one)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> tuple[Dist, bool]:
    """Join the torchrun process group when WORLD_SIZE > 1 (NCCL on CUDA, gloo on CPU).

    Returns:
        (dist info, whether this call created the group and so must destroy it).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), False
    info = Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if dist.is_initialized():
        return info, False
    if device.type == "cuda":
        torch.cuda.set_device(info.local_rank)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info, True


# ----------------------------------------------------------------------------- run files


def _rng_state() -> dict[str, Any]:
    """Global RNG states, in types that ``torch.load(weights_only=True)`` accepts."""
    np_state = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            **np_state,
            "state": {"key": np_state["state"]["key"].tolist(), "pos": int(np_state["state"]["pos"])},
        },
        "python": random.getstate(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np_state = dict(state["numpy"])
    np_state["state"] = {"key": np.asarray(np_state["state"]["key"], dtype=np.uint32), "pos": np_state["state"]["pos"]}
    np.random.set_state(np_state)
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_run_state(
    run: Path, model: KeypointNet, optimizer: torch.optim.Optimizer, step: int, extra: dict[str, Any]
) -> None:
    """Write RUN/state.pt atomically: everything :func:`train` needs to resume at ``step``."""
    state = {
        "step": step,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "rng": _rng_state(),
        **extra,
    }
    atomic_write(run / STATE_FILE, lambda tmp: torch.save(state, tmp))


def load_run_state(run: Path) -> dict[str, Any]:
    """Read RUN/state.pt without executing pickled code."""
    path = run / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no training state to resume from")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors come in many types; all mean "not a state file"
        raise ValueError(f"{path}: not a readable training state ({str(e).splitlines()[0]})") from None


def read_run_config(run: str | os.PathLike) -> TrainConfig:
    """The TrainConfig stored in RUN/config.json."""
    path = Path(run) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no run configuration (is {run} a training run?)")
    return from_dict(TrainConfig, json.loads(path.read_text()))


def _check_resumable(saved: TrainConfig, cfg: TrainConfig, run: Path) -> None:
    a, b = to_dict(saved), to_dict(cfg)
    changed = sorted(k for k in a if a[k] != b[k] and k not in RESUMABLE_CHANGES)
    if changed:
        raise ValueError(
            f"{run}: cannot resume with a different {', '.join(changed)} "
            f"(only {', '.join(sorted(RESUMABLE_CHANGES))} may change)"
        )


class CsvLog:
    """RUN/log.csv, one row per logged step; columns fixed by the first row."""

    def __init__(self, path: Path, columns: list[str], keep_until_step: int | None):
        self.path, self.columns = path, columns
        rows: list[dict] = []
        if keep_until_step is not None and path.is_file():
            # A run killed after its last checkpoint may have logged later steps; they are redone.
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= keep_until_step]

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)

        atomic_write(path, write)

    def append(self, row: dict[str, Any]) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore").writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )


def _tensorboard(run: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; log.csv has the same numbers
        return None
    return SummaryWriter(str(run / "tb"))


# ----------------------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    """What a finished (or stopped) run produced."""

    model_path: Path
    step: int
    val: dict[str, float] | None = None
    val_history: list[dict[str, float]] = field(default_factory=list)


def _loss_names(cfg: TrainConfig) -> list[str]:
    joint = cfg.onet_mode == "joint"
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
    if cfg.onet_mode == "joint" and not data.canonical:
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
    ddp, owns_group = init_distributed(dev)
    if dev.type == "cuda" and ddp.world_size > 1:
        dev = torch.device("cuda", ddp.local_rank)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _train(
            cfg, Path(data_dir), run, None if val_dir is None else Path(val_dir), resume, dev, ddp, until_step, progress
        )
    finally:
        torch.set_num_threads(old_threads)
        if owns_group:
            dist.destroy_process_group()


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
    from tqdm import tqdm

    # ---- run directory
    if resume:
        _check_resumable(read_run_config(run), cfg, run)
        state = load_run_state(run)
        if state["world_size"] != ddp.world_size:
            raise ValueError(
                f"{run}: the run used {state['world_size']} processes; "
                f"resume it with the same number (got {ddp.world_size})"
            )
    else:
        state = None
        if (run / STATE_FILE).exists() or (run / MODEL_FILE).exists():
            raise FileExistsError(f"{run} already holds a training run (resume it, or choose another output directory)")

    # ---- data
    train_data = PairDataset(data_dir, size=cfg.model.image_size)
    _check_data(train_data, cfg, str(data_dir))
    val_data = PairDataset(val_dir, size=cfg.model.image_size) if val_dir is not None else None

    # ---- model and optimizer
    torch.manual_seed(cfg.seed)  # weight initialisation
    model = KeypointNet(model_config_for(cfg))
    if cfg.init_checkpoint:
        load_initial_weights(model, cfg.init_checkpoint)
    if cfg.onet_mode == "pretrained":
        load_pretrained_onet(model, cfg.onet_checkpoint)
    model.to(dev)
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr, betas=(0.9, 0.999))
    start_step, elapsed0, val_history = 0, 0.0, []
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_step, elapsed0, val_history = state["step"], state["elapsed_s"], list(state["val_history"])
        _set_rng_state(state["rng"])
        log.info("resuming %s at step %d", run, start_step)
    net: nn.Module = model
    if ddp.world_size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    set_train_mode(model, cfg)
    amp = autocast_dtype(cfg.precision, dev)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True

    sampler = PairBatchSampler(len(train_data), cfg.batch_size, cfg.seed, ddp.rank, ddp.world_size, start_step)
    loader = DataLoader(
        train_data,
        batch_sampler=sampler,
        num_workers=cfg.num_workers,
        pin_memory=dev.type == "cuda",
        persistent_workers=False,
    )

    # ---- outputs (rank 0)
    names = _loss_names(cfg)
    csv_log = tb = None
    if ddp.is_main:
        run.mkdir(parents=True, exist_ok=True)
        if state is None:
            write_text(run / CONFIG_FILE, json.dumps(to_dict(cfg), indent=2) + "\n")
        columns = [
            "step",
            "epoch",
            "elapsed_s",
            "images_per_s",
            "loss",
            *names,
            "grad_norm",
            "true_flag",
            "val_median_deg",
            "val_mean_deg",
        ]
        csv_log = CsvLog(run / LOG_FILE, columns, keep_until_step=start_step if state is not None else None)
        tb = _tensorboard(run)
        log.info(
            "training %s: %d pairs, %d steps of %d x %d process(es), %s, autocast %s",
            run,
            len(train_data),
            cfg.steps,
            cfg.batch_size,
            ddp.world_size,
            dev,
            amp or "off",
        )

    def validate(step: int) -> dict[str, float] | None:
        if val_data is None or not ddp.is_main:
            return None
        summary = {"step": step, **summarize_errors(rotation_errors_deg(model, val_data, dev, cfg.val_pairs))}
        set_train_mode(model, cfg)  # a frozen O-Net stays in eval mode
        val_history.append(summary)
        return summary

    def checkpoint(step: int, elapsed: float) -> Path:
        val = val_history[-1] if val_history else None
        save_run_state(
            run,
            model,
            optimizer,
            step,
            {"elapsed_s": elapsed, "val_history": val_history, "world_size": ddp.world_size},
        )
        info = {
            "train_config": to_dict(cfg),
            "step": step,
            "val": val,
            "world_size": ddp.world_size,
            "data": str(data_dir),
        }
        return save_model(run / MODEL_FILE, model, info)

    # ---- loop
    stop = min(cfg.steps, until_step) if until_step is not None else cfg.steps
    bar = tqdm(
        total=cfg.steps, initial=start_step, desc="train", disable=not (progress and ddp.is_main), dynamic_ncols=True
    )
    if start_step == 0 and (v := validate(0)) is not None:
        log.info("step 0 (untrained): held-out median rotation error %.1f deg", v["median_deg"])
        csv_log.append({"step": 0, "val_median_deg": v["median_deg"], "val_mean_deg": v["mean_deg"]})
    sums: dict[str, Tensor] = {}
    window_start, window_steps = time.perf_counter(), 0
    t0 = time.perf_counter() - elapsed0
    step = start_step
    model_path = run / MODEL_FILE
    batches = iter(loader)
    while step < stop:
        batch = to_device(next(batches), dev, cfg.channels_last)
        parts = train_step(net, optimizer, batch, step, cfg, amp, ddp.rank)
        step += 1
        window_steps += 1
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.update(1)

        val = validate(step) if step % cfg.val_every == 0 or step == stop else None
        if ddp.is_main and (step % cfg.log_every == 0 or val is not None or step == stop):
            now = time.perf_counter()
            means = {k: float(v) / window_steps for k, v in sums.items()}
            if not math.isfinite(means["loss"]):  # checked per log window, not per step: no sync in the hot path
                raise FloatingPointError(
                    f"non-finite training loss between steps {step - window_steps} and {step}; "
                    f"the last checkpoint in {run} is from before (resume, or lower --lr)"
                )
            row = {
                "step": step,
                "epoch": (step - 1) // sampler.per_epoch,
                "elapsed_s": now - t0,
                "images_per_s": 2 * cfg.batch_size * ddp.world_size * window_steps / max(now - window_start, 1e-9),
                "true_flag": int(uses_true_flag(step - 1, cfg)),
                **means,
            }
            if val is not None:
                row.update(val_median_deg=val["median_deg"], val_mean_deg=val["mean_deg"])
            csv_log.append(row)
            if tb is not None:
                for k, v in row.items():
                    if isinstance(v, float) and k != "elapsed_s":
                        tb.add_scalar(k, v, step)
            postfix = {"loss": f"{means['loss']:.3f}"}
            if "pose" in means:
                postfix["pose"] = f"{math.degrees(means['pose']):.1f}deg"
            if val_history:
                postfix["val"] = f"{val_history[-1]['median_deg']:.1f}deg"
            bar.set_postfix(postfix)
            sums, window_start, window_steps = {}, now, 0
        if ddp.is_main and (step % cfg.checkpoint_every == 0 or step == stop):
            model_path = checkpoint(step, time.perf_counter() - t0)
    bar.close()
    if tb is not None:
        tb.close()
    if ddp.is_main:
        v = val_history[-1] if val_history else None
        log.info(
            "stopped at step %d%s", step, f"; held-out median rotation error {v['median_deg']:.1f} deg" if v else ""
        )
    return TrainResult(model_path, step, val_history[-1] if val_history else None, list(val_history))


__all__ = [
    "preset",
    "validate_config",
    "train",
    "train_step",
    "forward_pair",
    "pair_loss",
    "uses_true_flag",
    "rotation_errors_deg",
    "summarize_errors",
    "PairBatchSampler",
    "TrainResult",
    "read_run_config",
]
