"""``make demo``: the project's main job on its embedded defaults, in well under a minute.

    python -m kpn_core.demo --out demo_out

Steps (one function each, so later steps can be added without touching these):

1. :func:`render_step` renders a small car dataset (procedural shapes on builtin
   photo backgrounds) with a preview contact sheet of views and landmarks.

Prints where its pictures and numbers went.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from .render import RenderConfig, render_dataset
from .shapes import LANDMARK_NAMES

logger = logging.getLogger(__name__)

DEMO_RENDER = RenderConfig(category="car", models=8, pairs_per_model=4, size=128, seed=0, backgrounds="builtin", preview=True)


def render_step(out: Path, cfg: RenderConfig = DEMO_RENDER) -> dict:
    """Render the demo dataset into ``out / "data"`` (replacing an earlier demo's).

    Returns:
        a summary: dataset path, preview path, number of views, pairs and images/s.
    """
    root = out / "data"
    t = time.perf_counter()
    render_dataset(root, cfg, overwrite=True, progress=True)
    seconds = time.perf_counter() - t
    n_views = sum(1 for _ in (root / "views.jsonl").open())
    return {
        "dataset": str(root),
        "preview": str(root / "preview.png"),
        "views": n_views,
        "pairs": n_views // 2,
        "seconds": round(seconds, 2),  # start-up included; benchmarks/render.py measures throughput
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kpn_core.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="folder for everything the demo makes (default: %(default)s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"render": render_step(out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    r = summary["render"]
    print(f"\nrendered {r['views']} views ({r['pairs']} pairs) of {DEMO_RENDER.models} procedural {DEMO_RENDER.category}s "
          f"in {r['seconds']} s (start-up included; `make bench` measures throughput)")
    print(f"  dataset:  {r['dataset']}  (format: docs/dataset-format.md)")
    n_landmarks = len(LANDMARK_NAMES[DEMO_RENDER.category])
    print(f"  pictures: {r['preview']}  (pairs of views with their {n_landmarks} named landmarks)")
    print(f"  numbers:  {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
