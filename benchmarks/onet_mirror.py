"""Does the O-Net see a mirrored car as facing the other way? Flag accuracy with mirror averaging.

    .venv/bin/python benchmarks/onet_mirror.py --ckpt RUN/model.safetensors --data data/eval14/a-heldout [...]

A car mirrored left-right faces the other way, so the O-Net's front-minus-back margin
``m = u_front - u_back`` of the mirrored image should be ``-m``. For each view this prints
(one JSON line per dataset) the flag accuracy of the O-Net as it runs (``plain``), of the
mirrored image's flag negated (``mirrored``), and of the averaged margin
``m(x) - m(mirror(x))`` (``averaged``, twice the O-Net's cost), how often plain and mirrored
agree and how right they are where they do, and the accuracy in the fifth of views with the
smallest margins. True flags come from the views' poses (the dataset's canonical frame).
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
from kpn_core.geometry import orientation_flag
from kpn_core.model import flag_from_onet_uv, mirror_averaged_uv


def onet_uv(onet: torch.nn.Module, images: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """(B, 2, 2) O-Net front/back pixels of (B, 3, S, S) images."""
    with torch.inference_mode():
        return torch.cat([onet(images[i : i + batch])["uv"] for i in range(0, len(images), batch)])


def margins(uv: torch.Tensor) -> np.ndarray:
    """(B,) margins u_front - u_back."""
    return (uv[:, 0, 0] - uv[:, 1, 0]).numpy()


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
    return {
        "data": data,
        "views": len(views),
        "plain": round(float(np.mean(plain == true)), 4),
        "mirrored": round(float(np.mean(mirrored == true)), 4),
        "averaged": round(float(np.mean(averaged == true)), 4),
        "agree_share": round(float(agree.mean()), 4),
        "plain_where_agree": round(float(np.mean((plain == true)[agree])), 4),
        "plain_smallest_margin_fifth": round(float(np.mean((plain == true)[small])), 4),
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
