"""What a training run reports: log.csv rows, TensorBoard scalars, the progress bar, validation lines.

Rank 0 writes them (:class:`RunLog`; no-ops on the other ranks); :class:`LogWindow` sums the
loss parts between two log rows without a device sync per step.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from torch import Tensor

from .config import TrainConfig, to_dict
from .files import write_text
from .run_files import CONFIG_FILE, LOG_FILE, CsvLog, tensorboard_writer

if TYPE_CHECKING:
    from .distributed import Dist


def loss_names(cfg: TrainConfig) -> list[str]:
    """The loss parts a run with ``cfg`` logs (log.csv columns), in order."""
    joint = cfg.onet_mode == "joint"
    if cfg.onet_only:
        return ["orientation"]
    if cfg.supervised:
        return ["landmarks"] + (["orientation"] if joint else [])
    unsupervised = ["pose", "consistency", "separation", "silhouette", "variance"]
    rigidity = ["rigidity"] if cfg.loss.rigidity > 0 else []
    return unsupervised + rigidity + (["orientation"] if joint else [])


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


class LogWindow:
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


class RunLog:
    """Rank 0's outputs of a run: log.csv, TensorBoard and the progress bar (no-ops on other ranks)."""

    def __init__(self, cfg: TrainConfig, run: Path, ddp: Dist, start_step: int, resumed: bool, progress: bool):
        from tqdm import tqdm

        self.cfg, self.ddp = cfg, ddp
        self.csv = self.tb = self.last_val = None
        if ddp.is_main:
            run.mkdir(parents=True, exist_ok=True)
            if not resumed:
                write_text(run / CONFIG_FILE, json.dumps(to_dict(cfg), indent=2) + "\n")
            columns = ["step", "epoch", "elapsed_s", "images_per_s", "loss", *loss_names(cfg), "grad_norm",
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
        self, step: int, epoch: int, window: LogWindow, elapsed: float, val: dict[str, float] | None, true_flag: bool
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
