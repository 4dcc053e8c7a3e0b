"""The ``kpn`` command: one subcommand per module in this package.

Each subcommand module defines ``add_parser(subparsers)`` returning its parser with
``func`` set to a handler ``(args) -> int``. Handlers are thin: they build a config
from the flags and call a library function. Every failure is reported by
:func:`kpn_core.errors.run_command`: one line on stderr naming the culprit, exit
status 2 (130 on Ctrl-C, 143 on SIGTERM), the traceback only with ``-v``. Expected
failures (bad input, missing files) are the exceptions in ``USER_ERRORS``.
"""
from __future__ import annotations

import os

# Before torch is imported: GNU OpenMP's default spinning wait makes two threads
# several times slower than one whenever anything else runs on a small CPU
# (docs/performance.md). A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import importlib
import importlib.util
import logging
import sys

from .. import logs
from ..checkpoint import CheckpointError
from ..dataset import DatasetError
from ..errors import run_command

# Order shown in --help. A subcommand appears once its module exists.
SUBCOMMANDS = ("render", "backgrounds", "train", "calibrate", "eval", "predict", "export", "finetune")
USER_ERRORS = (DatasetError, CheckpointError, FileExistsError, FileNotFoundError, ValueError)


def add_model_flag(p: argparse.ArgumentParser, what: str = "model file") -> None:
    """``--ckpt``, defaulting to the shipped model (kpn_core.checkpoint.SHIPPED_MODEL)."""
    from ..checkpoint import SHIPPED_MODEL

    p.add_argument("--ckpt", default=str(SHIPPED_MODEL), help=f"{what}: RUN/model, RUN/model.safetensors or RUN "
                   "(default: the shipped model, kpn_core/models/default.safetensors)")


def add_inference_flags(p: argparse.ArgumentParser, precision: str, batch: int, what: str) -> None:
    """``--device``, ``--precision`` and ``--batch`` of the commands that run a model (eval, predict)."""
    from ..fast import PRECISIONS

    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--precision", default=precision, choices=PRECISIONS,
                   help="inference path (kpn_core.fast): fp32 is the exact eager reference, auto the fastest for "
                   "the device, within 0.5 px of it (default: %(default)s)")  # fmt: skip
    p.add_argument("--batch", type=int, default=batch, help=f"{what} per network call (default: %(default)s)")
    p.add_argument(
        "--onet-mirror",
        action="store_true",
        help="orientation flag from the O-Net's points averaged with the mirrored image's: fewer flipped "
        "(about 180 deg wrong) views where the O-Net is noisy, twice its cost (not with --precision onnx)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kpn",
        description="KeypointNet: learn category-specific 3D keypoints from pairs of views with known relative pose.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, and tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        if importlib.util.find_spec(f"{__name__}.{name}") is not None:
            importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logs.configure(logging.DEBUG if args.verbose else logging.INFO)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return run_command(f"kpn {args.command}", lambda: args.func(args), verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
