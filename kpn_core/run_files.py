"""The files of a training run directory ``RUN`` (layout in kpn_core.train).

Writes are atomic (kpn_core.files); the training state loads without executing
pickled code (``torch.load(weights_only=True)``), so its RNG states are stored in
plain types.
"""

from __future__ import annotations

import csv
import json
import os
import random
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .config import TrainConfig, from_dict, to_dict
from .files import atomic_write, refuse_other_files
from .model import KeypointNet

if TYPE_CHECKING:
    from .distributed import Dist

# Fields that may differ between a run and its resumption: they do not change the maths.
RESUMABLE_CHANGES = frozenset({"steps", "num_workers", "log_every", "checkpoint_every", "val_every", "val_pairs"})
MODEL_FILE = "model.safetensors"
STATE_FILE = "state.pt"
CONFIG_FILE = "config.json"
LOG_FILE = "log.csv"


def rng_state() -> dict[str, Any]:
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


def set_rng_state(state: dict[str, Any]) -> None:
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
        "rng": rng_state(),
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


def resumed_data(
    state: dict[str, Any], run: Path, data_dir: Path | None, val_dir: Path | None
) -> tuple[Path, Path | None]:
    """The training and validation folders of a resumed run: those given, else the ones its state
    recorded (absolute paths, saved with every checkpoint).

    Raises:
        ValueError: no training folder given and the state predates recorded folders.
        FileNotFoundError: a recorded folder is no longer there.
    """
    if data_dir is None:
        if "data_dir" not in state:
            raise ValueError(f"{run}: its state does not say which data it was trained on: resume with --data")
        data_dir = Path(state["data_dir"])
        if not data_dir.is_dir():
            raise FileNotFoundError(f"{run}: it was trained on {data_dir}, which is gone: resume with --data")
    if val_dir is None and state.get("val_dir") is not None:
        val_dir = Path(state["val_dir"])
        if not val_dir.is_dir():
            raise FileNotFoundError(f"{run}: it was validated on {val_dir}, which is gone: resume with --val")
    return data_dir, val_dir


def read_run_config(run: str | os.PathLike) -> TrainConfig:
    """The TrainConfig stored in RUN/config.json."""
    path = Path(run) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no run configuration (is {run} a training run?)")
    return from_dict(TrainConfig, json.loads(path.read_text()))


def check_resumable(saved: TrainConfig, cfg: TrainConfig, run: Path) -> None:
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


def tensorboard_writer(run: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; log.csv has the same numbers
        return None
    return SummaryWriter(str(run / "tb"))


# What a run directory may hold besides the run's own files being (re)written.
RUN_ENTRIES = {CONFIG_FILE, LOG_FILE, MODEL_FILE, STATE_FILE, "tb"}


def dataset_facts(meta: dict) -> dict:
    """What a resumed run's data must share with the data it was started on."""
    return {
        "category": meta.get("category"),
        "source": meta.get("source"),
        "landmark_names": list(meta.get("landmark_names", [])),
    }


def open_run(cfg: TrainConfig, run: Path, resume: bool, ddp: Dist) -> dict[str, Any] | None:
    """The saved state to resume from (None for a new run), after checking that it may be."""
    if not resume:
        if (run / STATE_FILE).exists() or (run / MODEL_FILE).exists():
            raise FileExistsError(f"{run} already holds a training run (resume it, or choose another output directory)")
        refuse_other_files(run, RUN_ENTRIES, "a run directory must be new or empty")
        return None
    check_resumable(read_run_config(run), cfg, run)
    state = load_run_state(run)
    if state["world_size"] != ddp.world_size:
        raise ValueError(
            f"{run}: the run used {state['world_size']} processes; "
            f"resume it with the same number (got {ddp.world_size})"
        )
    return state
