"""``kpn train``: train KeypointNet on a kpn dataset.

The configuration is resolved in layers, each overriding the one before:
dataclass defaults (the paper's setup) -> ``--preset`` -> ``--config FILE.json`` ->
individual flags. With ``--resume`` the run's own config.json replaces the first
three layers. Every field of TrainConfig, ModelConfig and LossConfig has a flag
(generated from the dataclasses, so none can be forgotten and their defaults are
the library's); common ones have short aliases (``--batch``, ``--keypoints``,
``--size``, ``--noise``, ``--workers``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

from ..augment import AugmentConfig
from ..config import PRESETS, LossConfig, ModelConfig, TrainConfig, from_dict, to_dict

log = logging.getLogger(__name__)

# (section, field) -> extra flag names. Sections: "" = TrainConfig, "model", "loss".
ALIASES: dict[tuple[str, str], tuple[str, ...]] = {
    ("", "batch_size"): ("--batch",),
    ("", "num_workers"): ("--workers",),
    ("model", "num_keypoints"): ("--keypoints",),
    ("model", "image_size"): ("--size",),
    ("loss", "pose_noise"): ("--noise", "--pose-noise"),
    ("loss", "separation_delta"): ("--separation-delta",),
}
# Not flags: derived from onet_mode when the network is built (kpn_core.train.model_config_for).
DERIVED = {("model", "use_onet")}


def _fields() -> list[tuple[str, dataclasses.Field, Any]]:
    """(section, field, default) for every configurable field."""
    out = []
    for section, cls in (("", TrainConfig), ("model", ModelConfig), ("loss", LossConfig)):
        defaults = cls()
        for f in dataclasses.fields(cls):
            if section == "" and f.name in ("model", "loss", "augment"):
                continue
            if (section, f.name) in DERIVED:
                continue
            out.append((section, f, getattr(defaults, f.name)))
    return out


def flag_name(section: str, name: str) -> str:
    """``--steps``, ``--image-size`` (model fields), ``--loss-pose`` (loss fields)."""
    base = name.replace("_", "-")
    return f"--loss-{base}" if section == "loss" else f"--{base}"


def dest_name(section: str, name: str) -> str:
    return f"{section}__{name}" if section else name


def _positive_ints(text: str) -> tuple[int, ...]:
    """A tuple field's value (``--dilations 1,2,4``, ``--onet-widths 24,48``)."""
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train",
        help="train KeypointNet on a dataset",
        description="Train KeypointNet on the pairs of a kpn dataset. Defaults are the paper's setup; "
        "--preset small trains on a CPU, --preset strided about 3x faster a step. See docs/training.md.",
    )
    p.add_argument("--data", type=Path, default=None,
                   help="training dataset directory (with --resume: default the run's own, saved in its state)")
    p.add_argument("--out", required=True, type=Path, help="run directory (model, state, logs)")
    p.add_argument("--val", type=Path, default=None,
                   help="held-out dataset for the validation figure (with --resume: default the run's own)")
    p.add_argument("--config", type=Path, default=None, help="JSON file with TrainConfig fields (as RUN/config.json)")
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="starting configuration (default: paper, the dataclass defaults)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped "
                   "(Ctrl-C or SIGTERM saves the step under way first)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--until-step", type=int, default=None, help="stop after this step with a checkpoint (resume later)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads per process (default: PyTorch's, one per core; 1 is faster on a busy machine)",
    )
    p.add_argument(
        "--augment-backgrounds",
        metavar="SPEC",
        default=None,
        help="augment training views when they are loaded (AugmentConfig's defaults: a new photo behind the object "
        "every time, colour, blur, noise, grey-scale, JPEG) with the photos of SPEC: builtin, a folder (the "
        "training part of `kpn backgrounds fetch`) or none (camera effects only); other AugmentConfig fields: "
        '--config FILE with {"augment": {...}} (default: the preset\'s, none)',
    )
    p.add_argument("--no-augment", action="store_true", help="no augmentation (images as stored)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--show-config", action="store_true", help="print the resolved configuration as JSON and exit")

    groups = {
        "": p.add_argument_group("training (TrainConfig)"),
        "model": p.add_argument_group("network (ModelConfig)"),
        "loss": p.add_argument_group("losses (LossConfig)"),
    }
    for section, f, default in _fields():
        key = (section, f.name)
        names = (flag_name(section, f.name), *ALIASES.get(key, ()))
        # Flags default to "not given" so that presets and config files are not
        # overridden; the help shows the dataclass default instead.
        kw: dict[str, Any] = dict(dest=dest_name(section, f.name), default=argparse.SUPPRESS)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        help_text = f"{f.metadata['help']} (default: {shown})"
        if isinstance(default, bool):
            groups[section].add_argument(*names, action=argparse.BooleanOptionalAction, help=help_text, **kw)
            continue
        if isinstance(default, tuple):
            kw["type"] = _positive_ints
        elif default is None:  # an optional field: its annotation says of what
            kw["type"] = float if str(f.type).startswith("float") else str
        else:
            kw["type"] = type(default)
        if f.metadata["choices"] is not None:
            kw["choices"] = f.metadata["choices"]
        else:
            kw["metavar"] = "N" if kw["type"] is int else "X" if kw["type"] is float else f.name.split("_")[-1].upper()
        groups[section].add_argument(*names, help=help_text, **kw)
    p.set_defaults(func=run)
    return p


def explicit_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields given on the command line, as a nested TrainConfig dict."""
    out: dict[str, Any] = {}
    for section, f, _ in _fields():
        dest = dest_name(section, f.name)
        if hasattr(args, dest):
            value = getattr(args, dest)
            target = out.setdefault(section, {}) if section else out
            target[f.name] = list(value) if isinstance(value, tuple) else value
    if getattr(args, "augment_backgrounds", None) is not None and getattr(args, "no_augment", False):
        raise ValueError("--augment-backgrounds and --no-augment contradict each other")
    if getattr(args, "augment_backgrounds", None) is not None:
        out["augment"] = {**to_dict(AugmentConfig()), "backgrounds": args.augment_backgrounds}
    elif getattr(args, "no_augment", False):
        out["augment"] = to_dict(AugmentConfig.none())
    return out


def _merge(base: dict, update: dict) -> dict:
    merged = dict(base)
    for k, v in update.items():
        merged[k] = _merge(base.get(k, {}), v) if isinstance(v, dict) else v
    return merged


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """Apply the layers: defaults or RUN/config.json, preset, --config, flags."""
    from ..config import preset
    from ..run_files import read_run_config

    if args.resume:
        if args.preset:
            raise ValueError("--preset cannot be combined with --resume (the run's config.json is used)")
        base = to_dict(read_run_config(args.out))
    else:
        base = to_dict(preset(args.preset or "paper"))
    if args.config is not None:
        try:
            file_cfg = json.loads(Path(args.config).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{args.config}: config file not found") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{args.config}:{e.lineno}: invalid JSON ({e.msg})") from None
        if not isinstance(file_cfg, dict):
            raise ValueError(f"{args.config}: expected a JSON object of TrainConfig fields")
        base = _merge(base, file_cfg)
    merged = _merge(base, explicit_overrides(args))
    where = str(args.config) if args.config is not None else "configuration"
    try:
        return from_dict(TrainConfig, merged)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def run(args: argparse.Namespace) -> int:
    from ..config import validate_config
    from ..train import train

    if args.data is None and not args.resume:
        raise ValueError("--data: a new run needs its training dataset (only --resume finds the run's own)")
    cfg = resolve_config(args)
    validate_config(cfg)
    if args.show_config:
        print(json.dumps(to_dict(cfg), indent=2))
        return 0
    result = train(
        cfg,
        args.data,
        args.out,
        val_dir=args.val,
        resume=args.resume,
        device=args.device,
        until_step=args.until_step,
        progress=not args.no_progress,
        threads=args.threads,
    )
    if int(os.environ.get("RANK", "0")) != 0:  # torchrun: one summary line, from rank 0
        return 0
    line = f"{result.model_path} (step {result.step})"
    if result.val is not None:
        from ..train_log import describe_validation

        line += f"; held-out {describe_validation(result.val)}"
    print(line)
    return 0
