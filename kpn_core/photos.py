"""Real photographs: scikit-image's bundled ones, or a folder of them.

They serve as render backgrounds (random crops behind the object, kpn_core.render)
and as calibration images for the bf16 keypoint guard (kpn_core.fused). The bundled
photos install with scikit-image, so neither needs a download.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .image_files import check_image_file

if TYPE_CHECKING:  # torch is imported on use: render workers never load it
    from torch import Tensor

logger = logging.getLogger(__name__)

# The colour photographs among scikit-image's bundled data (the rest are grey,
# synthetic charts or logos). They install with the package, so the default
# backgrounds need no download.
BUILTIN_BACKGROUNDS = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "motorcycle_left.png",
    "motorcycle_right.png",
    "retina.jpg",
    "rocket.jpg",
)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
CALIBRATION_PHOTOS = ("motorcycle_left.png", "color.png", "retina.jpg", "hubble_deep_field.jpg")
SAMPLE_PHOTOS = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "rocket.jpg",
    "motorcycle_left.png",
    "color.png",
    "retina.jpg",
    "hubble_deep_field.jpg",
)


def skimage_data_dir() -> Path:
    """scikit-image's data directory (ImportError where scikit-image is not installed)."""
    import skimage

    return Path(skimage.__file__).parent / "data"


def builtin_background_files() -> list[Path]:
    """Paths of the builtin background photos (scikit-image's data directory)."""
    root = skimage_data_dir()
    files = [root / name for name in BUILTIN_BACKGROUNDS if (root / name).is_file()]
    if not files:
        raise FileNotFoundError(f"no builtin background photos found in {root} (is scikit-image installed?)")
    return files


def builtin_training_files() -> list[Path]:
    """The builtin photos less those the background pool holds out (chelsea, rocket).

    The pool's held-out rule is a function of names (:func:`kpn_core.backgrounds.is_heldout`),
    so training on these never shows a photo of the pool's ``heldout/`` part.
    """
    return [f for f in builtin_background_files() if not _pool_holds_out(f)]


def builtin_heldout_files() -> list[Path]:
    """The builtin photos the background pool holds out (chelsea, rocket): never behind a
    training view of a run on the defaults (``builtin-train``) or on the pool's ``train/``."""
    return [f for f in builtin_background_files() if _pool_holds_out(f)]


def _pool_holds_out(photo: Path) -> bool:
    from .backgrounds import group_key, is_heldout  # backgrounds imports this module

    return is_heldout(group_key("scikit-image", f"skimage/data/{photo.name}"))


def background_files(spec: str) -> list[Path]:
    """Background image files of ``builtin``, ``builtin-train`` (:func:`builtin_training_files`),
    ``builtin-heldout`` (:func:`builtin_heldout_files`), ``none`` (empty list) or a directory."""
    if spec == "none":
        return []
    if spec == "builtin":
        return builtin_background_files()
    if spec == "builtin-train":
        return builtin_training_files()
    if spec == "builtin-heldout":
        return builtin_heldout_files()
    root = Path(spec).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(
            f"--backgrounds {spec}: not a directory (or 'builtin' / 'builtin-train' / 'builtin-heldout' / 'none')"
        )
    if (root / "manifest.json").is_file() and (root / "train").is_dir() and (root / "heldout").is_dir():
        # a pool from `kpn backgrounds fetch`: taking all of it would mix held-out photos into training
        raise ValueError(f"--backgrounds {spec}: a background pool; use {root / 'train'} or {root / 'heldout'}")
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"--backgrounds {spec}: no images ({', '.join(IMAGE_SUFFIXES)}) found")
    return files


@functools.lru_cache(maxsize=64)
def load_background(path: Path, size: int) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB photo with its short side scaled down to ``2 * size``; None if unreadable.

    Scaling once on load keeps every later crop-and-resize cheap; crops then span
    between 2/3 and 2 output sizes of the photo, a mild zoom range.
    """
    try:
        check_image_file(path)  # regular files only; a truncated JPEG would be half grey
    except ValueError:
        img = None
    else:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or min(img.shape[:2]) < 16:
        logger.warning("skipping unreadable background %s", path)
        return None
    s = 2 * size / min(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def random_crop(rng: np.random.Generator, photo: np.ndarray, size: int) -> np.ndarray:
    """A random square crop (a third to all of the short side), flipped at random, resized to size x size."""
    h, w = photo.shape[:2]
    side = int(rng.uniform(1 / 3, 1.0) * min(h, w))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = photo[y0 : y0 + side, x0 : x0 + side]
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if side > 2 * size else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interp)


def composite(rgb: np.ndarray, alpha: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """Put the object over a background: ``rgb + (1 - alpha) * background``.

    Args:
        rgb: (H, W, 3) uint8 object colour premultiplied by coverage (as rendered).
        alpha: (H, W) uint8 coverage.
        background: (H, W, 3) uint8, or None for black.
    Returns:
        (H, W, 3) uint8; anti-aliased edges blend into the photo instead of a dark fringe.
    """
    if background is None:
        return rgb
    a3 = cv2.merge([alpha, alpha, alpha])
    # cv2 arithmetic saturates and rounds in C: bg - bg * a / 255 + rgb, no float images
    return cv2.add(rgb, cv2.subtract(background, cv2.multiply(background, a3, scale=1.0 / 255.0)))


def sample_photos(size: int, names: tuple[str, ...] = SAMPLE_PHOTOS) -> Tensor:
    """(len(names), 3, size, size) RGB in [0, 1]: centred square crops of scikit-image's sample photographs.

    Where scikit-image is missing (a bare deployment machine), smooth random colour
    fields (seeded) stand in.
    """
    import torch
    import torch.nn.functional as F

    try:
        root = skimage_data_dir()
        out = []
        for name in names:
            bgr = cv2.imread(str(root / name), cv2.IMREAD_COLOR)
            h, w = bgr.shape[:2]
            s = min(h, w)
            crop = np.ascontiguousarray(bgr[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s, ::-1])
            out.append(cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA))
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float() / 255
    except (ImportError, AttributeError):  # AttributeError: cv2.imread gave None (file missing)
        g = torch.Generator().manual_seed(0)
        coarse = torch.rand(len(names), 3, 8, 8, generator=g)
        return F.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=False).clamp(0, 1)
