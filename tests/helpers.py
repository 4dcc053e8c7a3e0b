"""Builders shared by the test modules: tiny models, tiny datasets, tiny renders.

Plain functions (fixtures built from them live in conftest.py); import them as
``from helpers import small_model``. Everything is seeded, so tests are repeatable.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from kpn_core.config import ModelConfig, TrainConfig
from kpn_core.dataset_writer import DatasetWriter, view_record
from kpn_core.geometry import intrinsics_from_fov, look_at
from kpn_core.model import KeypointNet

SMALL_SIZE = 32  # image side of small_model()
TINY_MODEL = ModelConfig(image_size=16, channels=4, onet_channels=4, dilations=(1, 2), num_keypoints=4)


def small_model(seed: int = 0) -> KeypointNet:
    """An untrained 32 px network whose keypoints still vary with the image, in eval mode.

    Random BatchNorm statistics make its keypoints image-dependent (fresh statistics
    give nearly flat maps whose expectations all sit at the centre).
    """
    torch.manual_seed(seed)
    cfg = ModelConfig.small(image_size=SMALL_SIZE, num_keypoints=6, channels=8, onet_channels=4, dilations=(1, 2, 4))
    model = KeypointNet(cfg)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.01, 0.05)
    return model.eval()


def tiny_config(**kw) -> TrainConfig:
    """A training run of TINY_MODEL that takes a second: 24 steps of 2 pairs, float32."""
    base = dict(
        model=TINY_MODEL,
        steps=24,
        batch_size=2,
        num_workers=0,
        log_every=4,
        checkpoint_every=6,
        val_every=12,
        val_pairs=6,
        precision="fp32",
    )
    base.update(kw)
    return TrainConfig(**base)


def write_tiny_dataset(
    out: Path, landmarks: int = 4, objects: int = 3, views: int = 4, size: int = 16, seed: int = 0,
    fov_deg: float = 20.0,
) -> Path:
    """A real kpn dataset with noise images: enough for the mechanics, not for learning."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(fov_deg, size, size).numpy()
    meta = {
        "image_size": [size, size],
        "category": "test",
        "source": "render",
        "landmark_names": [f"l{i}" for i in range(landmarks)],
    }
    with DatasetWriter(out, meta) as w:
        for o in range(objects):
            lm = rng.uniform(-1, 1, (landmarks, 3)) if landmarks else None
            ids = []
            for v in range(views):
                d = rng.normal(size=3)
                d[2] = abs(d[2]) + 0.2
                d /= np.linalg.norm(d)
                T = look_at(
                    torch.tensor(7.0 * d),
                    torch.zeros(3, dtype=torch.float64),
                    torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                ).numpy()
                vid = f"o{o}v{v}"
                mask = np.zeros((size, size), np.uint8)
                mask[size // 4 : 3 * size // 4, size // 4 : 3 * size // 4] = 255
                w.write_image(f"images/{vid}.png", rng.integers(0, 255, (size, size, 3), dtype=np.uint8))
                w.write_image(f"masks/{vid}.png", mask)
                w.add_view(view_record(vid, f"images/{vid}.png", f"masks/{vid}.png", K, T, f"o{o}", lm))
                ids.append(vid)
            for i in range(views):
                for j in range(views):
                    if i != j:
                        w.add_pair(ids[i], ids[j])
    return out


def render_tiny(
    out: str | Path,
    category: str = "car",
    models: int = 2,
    pairs_per_model: int = 2,
    size: int = 64,
    seed: int = 0,
    backgrounds: str = "builtin",
    **fields,
) -> Path:
    """Render a small dataset into ``out`` (no progress bar); returns ``out``.

    2 models x 2 pairs at 64 px render in about a second after the first EGL context
    of the process.
    """
    from kpn_core.render import render_dataset

    return render_dataset(
        out,
        category=category,
        models=models,
        pairs_per_model=pairs_per_model,
        size=size,
        seed=seed,
        backgrounds=backgrounds,
        progress=False,
        **fields,
    )


def free_port() -> int:
    """A TCP port nobody listens on now (for a process group's rendezvous)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def infinite_loss_on(ranks: set[int], rank: int = 0) -> None:
    """Fault injection: from now on the training loss of process ``rank`` is infinite if it is in ``ranks``."""
    import math

    from kpn_core import train_step as step

    pair_loss = step.pair_loss

    def faulty(*args, **kwargs):
        total, parts = pair_loss(*args, **kwargs)
        return (total * math.inf, parts) if rank in ranks else (total, parts)

    step.pair_loss = faulty


def ddp_train_process(
    rank: int, world: int, port: int, cfg, data: Path, out: Path, results, inf_ranks: frozenset = frozenset()
) -> None:
    """One process of a gloo training job, as torchrun would start it; puts (rank, outcome) on ``results``."""
    import os

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world))
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1")
    from kpn_core.train import train

    infinite_loss_on(set(inf_ranks), rank)
    try:
        train(cfg, data, out, device="cpu", progress=False, threads=1)
        results.put((rank, "finished"))
    except Exception as e:  # reported to the test, which judges it
        results.put((rank, f"{type(e).__name__}: {e}"))


def build_deb(debs: Path, package: str, files: dict[str, bytes]) -> Path:
    """A real (small) Debian package ``debs/<package>_1.0_all.deb`` holding ``files`` (path in the
    package -> content), built with dpkg-deb: what ``apt-get download`` would have fetched."""
    import subprocess
    import tempfile

    debs.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / package
        for rel, data in files.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        (root / "DEBIAN").mkdir(parents=True)
        (root / "DEBIAN/control").write_text(
            f"Package: {package}\nVersion: 1.0\nArchitecture: all\nMaintainer: t <t@t>\nDescription: test\n"
        )
        deb = debs / f"{package}_1.0_all.deb"
        subprocess.run(["dpkg-deb", "--build", str(root), str(deb)], check=True, capture_output=True)
    return deb
