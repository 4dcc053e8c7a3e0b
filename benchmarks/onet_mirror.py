"""Does the O-Net see a mirrored car as facing the other way? Flag accuracy with mirror averaging.

    .venv/bin/python benchmarks/onet_mirror.py --ckpt RUN/model.safetensors --data data/eval14/a-heldout [...]

A car mirrored left-right faces the other way, so the O-Net's front-minus-back margin
``m = u_front - u_back`` of the mirrored image should be ``-m``. For each view this prints
(one JSON line per dataset) the flag accuracy of the O-Net as it runs (``plain``), of the
mirrored image's flag negated (``mirrored``), and of the averaged margin
``m(x) - m(mirror(x))`` (``averaged``, twice the O-Net's cost), how often plain and mirrored
agree and how right they are where they do, and the accuracy in the fifth of views with the
smallest margins. True flags come from the views' poses (the dataset's canonical frame).

``by_true_margin``: the plain accuracy in each fifth of the views sorted by the TRUE margin
``|u_front - u_back|`` (pixels of the S x S input, from the pose), and ``wrong_in_smallest_fifth``:
the share of all wrong flags that fall in the fifth nearest to nose-on or tail-on, where front and
back project close together and only the face seen tells which way the car points.
``by_elevation``: the plain accuracy and the number of views in 15-degree bins of the camera's
elevation above the ground plane (0: level with the car, as a robot on the road sees it).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from kpn_core.checkpoint import load_model
from kpn_core.data import load_view
from kpn_core.dataset import load_dataset
from kpn_core.geometry import camera_centers, orientation_flag, orientation_points, project, transform_points
from kpn_core.model import flag_from_onet_uv, mirror_averaged_uv


def onet_uv(onet: torch.nn.Module, images: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """(B, 2, 2) O-Net front/back pixels of (B, 3, S, S) images."""
    with torch.inference_mode():
        return torch.cat([onet(images[i : i + batch])["uv"] for i in range(0, len(images), batch)])


def margins(uv: torch.Tensor) -> np.ndarray:
    """(B,) margins u_front - u_back."""
    return (uv[:, 0, 0] - uv[:, 1, 0]).numpy()


def true_margins(views: list[dict]) -> np.ndarray:
    """(B,) |u_front - u_back| in pixels of the network input, from each view's pose and K."""
    T = torch.stack([v["cam_from_world"] for v in views]).double()
    K = torch.stack([v["K"] for v in views]).double()
    uv = project(transform_points(T, orientation_points(torch.float64).expand(len(views), 2, 3)), K)
    return (uv[:, 0, 0] - uv[:, 1, 0]).abs().numpy()


def elevations_deg(views: list[dict]) -> np.ndarray:
    """(B,) camera elevation above the object's ground plane (z = 0 up), degrees."""
    C = camera_centers(torch.stack([v["cam_from_world"] for v in views]).double())
    return np.degrees(np.arcsin((C[:, 2] / C.norm(dim=1)).clamp(-1, 1).numpy()))


def by_elevation(correct: np.ndarray, elevation: np.ndarray, step: float = 15.0) -> dict[str, list]:
    """Mean of ``correct`` and counts in ``step``-degree bins of ``elevation`` (empty bins left out)."""
    bins = np.floor(elevation / step).astype(int)
    out: dict[str, list] = {}
    for b in np.unique(bins):
        sel = bins == b
        out[f"{b * step:g}-{(b + 1) * step:g}"] = [round(float(correct[sel].mean()), 4), int(sel.sum())]
    return out


def by_fifths(correct: np.ndarray, key: np.ndarray) -> list[float]:
    """Mean of ``correct`` in each fifth of the items sorted by ``key`` (smallest first)."""
    return [round(float(np.mean(part)), 4) for part in np.array_split(correct[np.argsort(key)], 5)]


def mirror_report(model, data: str) -> dict:
    ds = load_dataset(data)
    if not ds.canonical_frame:
        raise ValueError(f"{data}: no canonical object frame, so no true flags")
    views = [load_view(ds.views[v], model.cfg.image_size) for v in sorted(ds.views)]
    images = torch.stack([v["image"] for v in views])
    true = np.array([int(orientation_flag(v["cam_from_world"].double(), v["K"].double())) for v in views])
    uv, uv_mirror = onet_uv(model.onet, images), onet_uv(model.onet, images.flip(-1))
    m_plain, m_mirror = margins(uv), margins(uv_mirror)
    averaged = flag_from_onet_uv(mirror_averaged_uv(uv, uv_mirror, images.shape[-1])).numpy() > 0  # the library's
    plain, mirrored = m_plain > 0, m_mirror < 0
    agree = plain == mirrored
    small = np.abs(m_plain) <= np.percentile(np.abs(m_plain), 20)
    margin = true_margins(views)
    wrong = plain != true
    nose_or_tail = margin <= np.percentile(margin, 20)
    return {
        "data": data,
        "views": len(views),
        "plain": round(float(np.mean(plain == true)), 4),
        "mirrored": round(float(np.mean(mirrored == true)), 4),
        "averaged": round(float(np.mean(averaged == true)), 4),
        "agree_share": round(float(agree.mean()), 4),
        "plain_where_agree": round(float(np.mean((plain == true)[agree])), 4),
        "plain_smallest_margin_fifth": round(float(np.mean((plain == true)[small])), 4),
        "by_true_margin": by_fifths(plain == true, margin),
        "true_margin_fifths_px": [round(float(q), 2) for q in np.percentile(margin, [20, 40, 60, 80])],
        "wrong_in_smallest_fifth": round(float(wrong[nose_or_tail].sum() / max(1, wrong.sum())), 4),
        "by_elevation": by_elevation(plain == true, elevations_deg(views)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="model file with an O-Net")
    ap.add_argument("--data", nargs="+", required=True, help="kpn datasets (rendered: canonical frame)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.ckpt)
    if model.onet is None:
        print(f"error: {args.ckpt}: the model has no O-Net", file=sys.stderr)
        return 2
    model.eval()
    for data in args.data:
        print(json.dumps(mirror_report(model, data)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
