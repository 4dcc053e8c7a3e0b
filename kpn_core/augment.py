"""Load-time compositing and image augmentation for training on renders.

Renders carry their silhouettes, so the photo behind the object need not be baked
in: :func:`augment_view` puts a fresh background behind the object every time a
view is loaded (a new photo, crop, scale, mirror, colour and blur), then degrades
the whole image as a camera would (colour jitter, blur, sensor noise, grey-scale
for mono cameras, JPEG artefacts). Rendering is paid once and every epoch sees new
backgrounds. Evaluation sets keep backgrounds baked in by ``kpn render --backgrounds``.

Every draw comes from ``numpy.random.default_rng([seed, epoch, pair, view])``
(:func:`view_rng`), so a sample depends only on the run's seed and its place in the
data order, not on the DataLoader's worker count, and ``kpn train --resume``
reproduces it exactly.

Images here are (H, W, 3) uint8 RGB (OpenCV memory layout, RGB channel order),
masks (H, W) bool; colour strengths are fractions of the full range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

# ----------------------------------------------------------------------------- configuration


@dataclass
class AugmentConfig:
    """What is done to a training view when it is loaded (:func:`augment_view`).

    Each probability is per view (the two views of a pair draw independently); a
    ``(lo, hi)`` pair is a uniform range. The defaults suit renders made on black
    (``kpn render --backgrounds none``) that a network should learn to see on real
    camera images; :meth:`none` turns everything off.
    """

    # background behind the object (outside its mask)
    # "none" | "builtin-train" (scikit-image's photos less the pool's held-out ones) | "builtin" | a folder
    # of photos (the training part of a pool: POOL/train)
    backgrounds: str = "builtin-train"
    background_prob: float = 0.95  # else the render's own background stays (black for --backgrounds none)
    background_scale: tuple[float, float] = (0.25, 1.0)  # crop side, as a fraction of the photo's short side
    background_colour: float = 0.3  # strength of the background's own brightness/contrast/saturation change
    background_hue: float = 0.08  # max hue rotation of the background, fraction of a full turn
    background_blur_prob: float = 0.3  # defocused backgrounds
    background_blur_sigma: tuple[float, float] = (0.5, 2.0)  # pixels of the output image
    # the composited image as a camera sees it
    jitter_prob: float = 0.8  # colour jitter of the whole image (object and background)
    brightness: float = 0.25  # gain in [1 - b, 1 + b]
    contrast: float = 0.25  # contrast about the image's mean grey in [1 - c, 1 + c]
    saturation: float = 0.3  # saturation in [1 - s, 1 + s]
    hue: float = 0.03  # hue rotation in [-h, h] of a full turn
    blur_prob: float = 0.2  # Gaussian blur (focus, motion averaged out)
    blur_sigma: tuple[float, float] = (0.3, 1.0)  # pixels of the output image
    noise_prob: float = 0.5  # Gaussian sensor noise, independent per pixel and channel
    noise_std: tuple[float, float] = (0.005, 0.03)  # fraction of the full range
    grey_prob: float = 0.1  # replace by its luma, all three channels equal (mono cameras)
    jpeg_prob: float = 0.3  # JPEG compression artefacts
    jpeg_quality: tuple[int, int] = (30, 90)  # OpenCV JPEG quality range

    @classmethod
    def none(cls) -> AugmentConfig:
        """No compositing and no augmentation: images exactly as stored."""
        return cls(
            backgrounds="none",
            background_prob=0.0,
            background_blur_prob=0.0,
            jitter_prob=0.0,
            blur_prob=0.0,
            noise_prob=0.0,
            grey_prob=0.0,
            jpeg_prob=0.0,
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AugmentConfig:
        """From a JSON dict (lists become tuples); unknown keys or bad values raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown AugmentConfig keys: {sorted(unknown)}")
        cfg = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
        cfg.validate()
        return cfg

    @property
    def composites(self) -> bool:
        """Whether any view may get a photo behind it (needs masks and background files)."""
        return self.backgrounds != "none" and self.background_prob > 0

    @property
    def active(self) -> bool:
        """Whether this configuration changes any image at all."""
        probs = (self.jitter_prob, self.blur_prob, self.noise_prob, self.grey_prob, self.jpeg_prob)
        return self.composites or any(p > 0 for p in probs)

    def validate(self) -> None:
        """Raise ValueError naming the first field with a bad value."""
        if not isinstance(self.backgrounds, str) or not self.backgrounds:
            raise ValueError(f"augment.backgrounds must be 'none', 'builtin' or a folder, got {self.backgrounds!r}")
        for name in ("background_prob", "background_blur_prob", "jitter_prob", "blur_prob", "noise_prob"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ("grey_prob", "jpeg_prob"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ("background_colour", "brightness", "contrast", "saturation"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        _check_range("background_hue", self.background_hue, 0.0, 0.5)
        _check_range("hue", self.hue, 0.0, 0.5)
        _check_interval("background_scale", self.background_scale, 1e-3, 1.0)
        _check_interval("background_blur_sigma", self.background_blur_sigma, 0.0, 20.0)
        _check_interval("blur_sigma", self.blur_sigma, 0.0, 20.0)
        _check_interval("noise_std", self.noise_std, 0.0, 0.5)
        _check_interval("jpeg_quality", self.jpeg_quality, 1, 100)
        if not all(isinstance(q, int) for q in self.jpeg_quality):
            raise ValueError(f"augment.jpeg_quality must be two integers, got {self.jpeg_quality!r}")


def _check_range(name: str, value: Any, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        raise ValueError(f"augment.{name} must be a number in [{lo}, {hi}], got {value!r}")


def _check_interval(name: str, value: Any, lo: float, hi: float) -> None:
    ok = (
        isinstance(value, (tuple, list))
        and len(value) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        and lo <= value[0] <= value[1] <= hi
    )
    if not ok:
        raise ValueError(f"augment.{name} must be (lo, hi) with {lo} <= lo <= hi <= {hi}, got {value!r}")


# ----------------------------------------------------------------------------- randomness


def view_rng(seed: int, epoch: int, pair: int, view: int) -> np.random.Generator:
    """The generator of one view's draws: a function of (seed, epoch, pair index, view 0/1) only."""
    return np.random.default_rng([int(seed), int(epoch), int(pair), int(view)])


# ----------------------------------------------------------------------------- background photos


@functools.lru_cache(maxsize=1024)
def pool_photo(path: str, short_side: int) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB photo, shrunk (never enlarged) to ``short_side``; None if unreadable.

    Cached per process (each DataLoader worker holds its own copy): a photo is
    decoded once, and crops of it are then cheap. 1024 photos at 192 px short side
    (64 px training) take about 170 MB.
    """
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None or min(img.shape[:2]) < 8:
        return None
    s = short_side / min(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ)


def colour_matrix(saturation: float, hue: float) -> np.ndarray:
    """(3, 3) RGB -> RGB matrix that scales saturation and rotates hue (in the YIQ plane).

    ``hue`` is a fraction of a full turn; the luma (Y) of every colour is kept.
    """
    c, s = math.cos(2 * math.pi * hue), math.sin(2 * math.pi * hue)
    m = np.array([[1.0, 0, 0], [0, saturation * c, -saturation * s], [0, saturation * s, saturation * c]])
    return (_YIQ_TO_RGB @ m @ _RGB_TO_YIQ).astype(np.float32)


def _jitter(img: np.ndarray, gain: float, contrast: float, sat: float, hue: float) -> np.ndarray:
    """Colour change of a float32 (H, W, 3) image in [0, 1]: matrix, contrast about mean grey, gain."""
    out = img.reshape(-1, 3) @ colour_matrix(sat, hue).T
    grey = float(out.mean())
    out = (out - grey) * contrast + grey
    out *= gain
    return out.reshape(img.shape)


def _draw_jitter(rng: np.random.Generator, b: float, c: float, s: float, h: float) -> tuple[float, ...]:
    return (
        float(rng.uniform(1 - b, 1 + b)),
        float(rng.uniform(1 - c, 1 + c)),
        float(rng.uniform(1 - s, 1 + s)),
        float(rng.uniform(-h, h)),
    )


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return img
    k = 2 * math.ceil(3 * sigma) + 1
    return cv2.GaussianBlur(img, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)


def random_background(
    rng: np.random.Generator, files: list[Path] | list[str], size: tuple[int, int], cfg: AugmentConfig
) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]: a random crop of a random photo, with its own colour and blur.

    The crop is square-ish with the output's aspect, its side a random fraction
    (``cfg.background_scale``) of the photo's short side, mirrored half the time.
    Unreadable files are skipped (another is drawn); if none is readable, ValueError.
    """
    h, w = size
    short = 3 * max(h, w)  # decoded once at this size, so the smallest crops still have detail
    for _ in range(8):
        photo = pool_photo(str(files[int(rng.integers(len(files)))]), short)
        if photo is not None:
            break
    else:
        raise ValueError(f"no readable background photo among {len(files)} files (e.g. {files[0]})")
    ph, pw = photo.shape[:2]
    frac = rng.uniform(*cfg.background_scale)
    side = max(2, int(round(frac * min(ph, pw))))
    ch, cw = (side, max(2, min(pw, round(side * w / h)))) if h >= w else (max(2, min(ph, round(side * h / w))), side)
    y0, x0 = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
    crop = photo[y0 : y0 + ch, x0 : x0 + cw]
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if ch > h else cv2.INTER_LINEAR
    bg = cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=interp).astype(np.float32) / 255.0
    c = cfg.background_colour
    bg = _jitter(bg, *_draw_jitter(rng, c, c, min(1.0, 2 * c), cfg.background_hue))
    if rng.uniform() < cfg.background_blur_prob:
        bg = _blur(bg, rng.uniform(*cfg.background_blur_sigma))
    return np.clip(bg, 0.0, 1.0)


# ----------------------------------------------------------------------------- one view


def object_layer(rgb: np.ndarray, mask: np.ndarray, size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray]:
    """The object alone, premultiplied, and its coverage, at the output size.

    Args:
        rgb: (H, W, 3) uint8 stored image.
        mask: (H, W) bool silhouette.
        size: (h, w) output size, or None to keep (H, W).
    Returns:
        ``obj`` (h, w, 3) float32 in [0, 1], zero outside the object; ``alpha`` (h, w, 1)
        float32 coverage. At the stored size alpha is the mask; when shrinking, both are
        area-averaged, so the silhouette edge is anti-aliased and ``obj`` stays
        premultiplied by ``alpha`` (composite as ``obj + (1 - alpha) * background``).
    """
    obj = rgb.astype(np.float32) * (1.0 / 255.0)
    alpha = mask.astype(np.float32)
    obj *= alpha[..., None]
    if size is not None and size != mask.shape:
        interp = cv2.INTER_AREA if size[0] <= mask.shape[0] else cv2.INTER_LINEAR
        obj = cv2.resize(obj, (size[1], size[0]), interpolation=interp)
        alpha = cv2.resize(alpha, (size[1], size[0]), interpolation=interp)
    return obj, alpha[..., None]


def camera_effects(rng: np.random.Generator, img: np.ndarray, cfg: AugmentConfig) -> np.ndarray:
    """Colour jitter, blur, noise, grey-scale, JPEG (in this order) of a float32 (H, W, 3) image in [0, 1].

    Returns (H, W, 3) uint8. Each effect is drawn with its probability in ``cfg``; the
    random numbers are drawn in a fixed order whether or not an effect is applied, so
    turning one effect on or off does not change the draws of the others.
    """
    u = rng.uniform(size=5)
    jitter = _draw_jitter(rng, cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue)
    sigma = rng.uniform(*cfg.blur_sigma)
    noise_std = rng.uniform(*cfg.noise_std)
    quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
    noise_seed = int(rng.integers(2**63))
    if u[0] < cfg.jitter_prob:
        img = _jitter(img, *jitter)
    if u[1] < cfg.blur_prob:
        img = _blur(img, sigma)
    if u[2] < cfg.noise_prob and noise_std > 0:
        img = img + np.random.default_rng(noise_seed).standard_normal(img.shape, dtype=np.float32) * noise_std
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if u[3] < cfg.grey_prob:
        grey = cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
        out = cv2.merge([grey, grey, grey])
    if u[4] < cfg.jpeg_prob:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def augment_view(
    rng: np.random.Generator,
    rgb: np.ndarray,
    mask: np.ndarray,
    size: tuple[int, int] | None,
    cfg: AugmentConfig,
    backgrounds: list[Path] | list[str],
) -> np.ndarray:
    """A training view: a new background behind the object, then camera effects.

    Args:
        rng: this view's generator (:func:`view_rng`).
        rgb: (H, W, 3) uint8 stored image; mask: (H, W) bool silhouette.
        size: (h, w) output size, or None for (H, W).
        cfg: what to do; backgrounds: photo files (empty: no compositing).
    Returns:
        (h, w, 3) uint8 RGB. Without camera effects, pixels fully inside the object
        (alpha 1) equal the stored (resized) object exactly; outside it they are photo.
    """
    out_size = tuple(size) if size is not None else mask.shape
    use_photo = rng.uniform() < cfg.background_prob and cfg.composites and len(backgrounds) > 0
    bg_seed = int(rng.integers(2**63))
    if use_photo:
        obj, alpha = object_layer(rgb, mask, out_size)
        bg = random_background(np.random.default_rng(bg_seed), backgrounds, out_size, cfg)
        img = obj + (1.0 - alpha) * bg
    else:
        img = rgb.astype(np.float32) * (1.0 / 255.0)
        if out_size != mask.shape:
            img = cv2.resize(img, (out_size[1], out_size[0]), interpolation=cv2.INTER_AREA)
    return camera_effects(rng, img, cfg)
