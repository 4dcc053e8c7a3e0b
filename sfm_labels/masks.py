"""Object masks for a sequence without a mask tool: a first-frame box, GrabCut, propagated.

``sfm-labels masks --images DIR --box X0,Y0,X1,Y1 --out MASKS`` (see :func:`propagate`):

1. frame 0: OpenCV's GrabCut initialised with the user's box (everything outside it is
   background);
2. every next frame: GrabCut initialised with the previous frame's mask: outside the
   mask dilated by ``search_px`` is background, the mask eroded by ``search_px`` is
   sure object, the band between is left to GrabCut's colour models; the largest
   connected component, with holes filled, is kept;
3. optionally (``static``) pixels that never change over a fixed-camera sequence are
   marked probable background (:func:`static_pixels`), which helps where object and
   background have the same colours.

Masks are written as PNGs named like the images (255 = object), which is what
``sfm-labels build --masks`` reads, with a contact sheet (:func:`contact_sheet`) to
check them by eye before building: masks steer the features SfM uses.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np


def _largest_filled(mask: np.ndarray) -> np.ndarray:
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros(mask.shape, np.uint8)
    if cnts:
        cv2.drawContours(out, [max(cnts, key=cv2.contourArea)], -1, 1, -1)
    return out > 0


def static_pixels(images: list[np.ndarray], tol: float = 4.0) -> np.ndarray:
    """(H, W) bool: pixels whose grey level stays within ``tol`` of its median in every frame.

    For a fixed camera this is the background (and object parts that happened not to
    move or are uniform), so it is used only as a *probable* background hint.
    """
    grey = np.stack([cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im for im in images]).astype(np.float32)
    grey = np.stack([cv2.GaussianBlur(g, (5, 5), 0) for g in grey])
    return np.max(np.abs(grey - np.median(grey, axis=0)[None]), axis=0) <= tol


def grabcut_box(image: np.ndarray, box: tuple[int, int, int, int], iterations: int = 5) -> np.ndarray:
    """(H, W) bool object mask of one BGR (or grey) image from a box (x0, y0, x1, y1), pixels, exclusive end."""
    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
    x0, y0, x1, y1 = box
    gc = np.zeros(img.shape[:2], np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(img, gc, (x0, y0, x1 - x0, y1 - y0), bgd, fgd, iterations, cv2.GC_INIT_WITH_RECT)
    return _largest_filled((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))


def grabcut_from_mask(
    image: np.ndarray, prior: np.ndarray, search_px: int = 15, iterations: int = 3, static: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) bool object mask of one image, starting from a nearby frame's mask ``prior``."""
    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * search_px + 1, 2 * search_px + 1))
    p = prior.astype(np.uint8)
    near = cv2.dilate(p, k) > 0
    core = cv2.erode(p, k) > 0
    gc = np.full(img.shape[:2], cv2.GC_BGD, np.uint8)
    gc[near] = cv2.GC_PR_BGD
    gc[prior] = cv2.GC_PR_FGD
    if static is not None:
        gc[prior & static] = cv2.GC_PR_BGD
    gc[core] = cv2.GC_FGD
    if not (gc == cv2.GC_FGD).any() and not (gc == cv2.GC_PR_FGD).any():
        return np.zeros(prior.shape, bool)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(img, gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return _largest_filled((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))


def propagate(
    images: list[np.ndarray],
    box: tuple[int, int, int, int],
    search_px: int | None = None,
    use_static: bool = False,
) -> list[np.ndarray]:
    """Masks of a whole sequence (input order) from a box on its first frame.

    Args:
        images: (H, W, 3) BGR or (H, W) grey uint8 frames of one size, in capture order.
        box: (x0, y0, x1, y1) around the object in the first frame, in its pixels
            (clipped to the image).
        search_px: how far the object may move between two frames (default 5 % of the
            longer side).
        use_static: mark never-changing pixels as probable background (fixed camera).
    Returns:
        per frame, (H, W) bool.
    Raises:
        ValueError: a box outside the image or empty, or images of different sizes.
    """
    h, w = images[0].shape[:2]
    if any(im.shape[:2] != (h, w) for im in images):
        raise ValueError("all images must have the same size")
    bx0, by0, bx1, by1 = (int(round(v)) for v in box)
    x0, y0, x1, y1 = max(bx0, 0), max(by0, 0), min(bx1, w), min(by1, h)  # a box over the border is clipped
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"--box {bx0},{by0},{bx1},{by1} is not inside the {w}x{h} first image (x0,y0,x1,y1)")
    if (x1 - x0) * (y1 - y0) >= 0.98 * w * h:
        raise ValueError("--box covers the whole image: GrabCut needs some background outside it")
    search_px = search_px or max(4, round(0.05 * max(h, w)))
    static = static_pixels(images) if use_static and len(images) > 2 else None
    masks = [grabcut_box(images[0], (x0, y0, x1, y1))]
    for im in images[1:]:
        masks.append(grabcut_from_mask(im, masks[-1], search_px, static=static))
    return masks


def contact_sheet(
    path: str | os.PathLike, images: list[np.ndarray], masks: list[np.ndarray], labels: list[str] | None = None,
    columns: int = 6, thumb: int = 200,
) -> Path:
    """A PNG grid of the frames with the background dimmed and the mask outline in green.

    Args:
        images: (H, W, 3) BGR or (H, W) grey uint8; masks: (H, W) bool; labels: text per tile.
    """
    tiles = []
    for k, (im, m) in enumerate(zip(images, masks, strict=True)):
        img = cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) if im.ndim == 2 else im.copy()
        img[~m] = (img[~m] * 0.3).astype(np.uint8)
        cnts, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, cnts, -1, (0, 255, 0), max(1, img.shape[1] // 320))
        s = thumb / max(img.shape[:2])
        t = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        if labels:
            cv2.putText(t, labels[k], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    th, tw = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * th, min(columns, len(tiles)) * tw, 3), np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * th:r * th + t.shape[0], c * tw:c * tw + t.shape[1]] = t
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    if not cv2.imwrite(str(tmp), sheet):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
    return path
