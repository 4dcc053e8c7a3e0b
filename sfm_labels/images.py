"""Input stage: read and check the user's images (or a video), stage them for COLMAP.

Every input is decoded once with OpenCV (which applies EXIF orientation), downscaled
so its longer side is at most ``max_image_size`` and written losslessly into the
work directory. COLMAP and the view cropper then read the very same pixels, so
phone photos whose EXIF rotation COLMAP would ignore cannot disagree with the crops.
"""
from __future__ import annotations

import hashlib
import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from kpn_core.image_files import check_image_file

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
ASPECT_TOLERANCE = 0.01  # relative difference of W/H below which two sizes are the same camera, rescaled


class InputError(ValueError):
    """The input cannot be used at all (exit status 2); the message names the culprit."""


@dataclass
class StagedImage:
    """One input image as COLMAP will see it.

    Attributes:
        name: file name inside the staged image folder (what COLMAP calls the image).
        source: the input file's name, or the frame index for a video.
        scale: staged size / original size (the same for both axes).
        mask: staged (H, W) bool mask path, or None.
    """

    name: str
    source: str | int
    scale: float
    mask: Path | None = None


@dataclass
class StagedInput:
    """The result of :func:`stage_images` / :func:`stage_video`."""

    image_dir: Path
    images: list[StagedImage]
    size: tuple[int, int]  # (H, W) of every staged image
    original_size: tuple[int, int]  # (H, W) of the inputs (the most common one)
    skipped: list[dict] = field(default_factory=list)  # {"file", "reason"}
    duplicates: list[dict] = field(default_factory=list)  # {"file", "same_as"}
    video: str | None = None
    exif_focal: float | None = None  # median EXIF focal length in pixels of the original size

    @property
    def names(self) -> list[str]:
        return [im.name for im in self.images]


FULL_FRAME_WIDTH_MM = 36.0  # the long side of a 35 mm film frame, the reference of EXIF's 35 mm focal length


def exif_focal_px(path: str | Path, long_side_px: int) -> float | None:
    """Focal length in pixels from EXIF ``FocalLengthIn35mmFilm``, or None when absent.

    ``f_px = f_35mm / 36 mm * long side``. Staged PNGs lose EXIF, so the prior that
    COLMAP would read from the original files is recovered here.
    """
    from PIL import Image  # a dependency: without it the prior must not vanish silently

    try:
        with Image.open(path) as im:
            f35 = im.getexif().get_ifd(0x8769).get(0xA405)  # Exif IFD, FocalLengthIn35mmFilm
    except Exception:  # no EXIF, or a file PIL cannot parse: simply no prior
        return None
    try:
        f35 = float(f35)
    except (TypeError, ValueError):
        return None
    return f35 / FULL_FRAME_WIDTH_MM * long_side_px if f35 > 0 else None


def list_image_files(folder: Path) -> list[Path]:
    """Files of ``folder`` in name order (not recursive, hidden files ignored)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: not a directory")
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def staged_scale(height: int, width: int, max_image_size: int) -> float:
    """Factor that brings the longer side down to ``max_image_size`` (never up)."""
    return min(1.0, max_image_size / max(height, width)) if max_image_size > 0 else 1.0


def _resize(image: np.ndarray, size_hw: tuple[int, int], nearest: bool = False) -> np.ndarray:
    if image.shape[:2] == size_hw:
        return image
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(image, (size_hw[1], size_hw[0]), interpolation=interp)


def _common_size(sizes: dict[str, tuple[int, int]]) -> tuple[int, int]:
    """The most common (H, W); refuses sizes whose aspect ratio differs from it.

    Images of one camera at another resolution are the same pinhole camera scaled,
    so they are resized to the common size. A different aspect ratio means another
    camera, crop or orientation, which one shared camera cannot describe.
    """
    (h0, w0), _ = Counter(sizes.values()).most_common(1)[0]
    odd = [n for n, (h, w) in sizes.items() if abs((w / h) / (w0 / h0) - 1.0) > ASPECT_TOLERANCE]
    if odd:
        h, w = sizes[odd[0]]
        raise InputError(
            f"{odd[0]} is {w}x{h} but most images are {w0}x{h0} (another aspect ratio: rotated or cropped?); "
            f"{len(odd)} image(s) differ: use images from one camera and orientation"
        )
    return h0, w0


def _mask_for(masks_dir: Path, stem: str) -> Path:
    for suffix in IMAGE_SUFFIXES:
        for name in (stem + suffix, stem + "_mask" + suffix):
            if (masks_dir / name).is_file():
                return masks_dir / name
    raise InputError(f"{masks_dir}: no mask for image {stem!r} (expected {stem}.png or {stem}_mask.png)")


def _stage(
    frames: Iterable[tuple[str | int, str, np.ndarray]],
    out_dir: Path,
    max_image_size: int,
    masks_dir: Path | None,
    skipped: list[dict],
    empty_message: str,
    video: str | None = None,
) -> StagedInput:
    """Write decoded frames (source, stem, BGR image) as PNGs of one common size.

    Raises InputError(``empty_message``) when no frame came.

    Frames are consumed one at a time and written at once, so memory stays at one
    full-size image however long the sequence is.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    records, seen, duplicates = [], {}, []
    for src, stem, img in frames:
        h, w = img.shape[:2]
        s = staged_scale(h, w, max_image_size)
        small = _resize(img, (round(h * s), round(w * s)))
        digest = hashlib.sha1(repr(small.shape).encode() + small.tobytes()).hexdigest()
        if digest in seen:  # identical pixels add no geometry and would make degenerate pairs
            duplicates.append({"file": src, "same_as": seen[digest]})
            logger.warning("skipping %s: identical to %s", src, seen[digest])
            continue
        seen[digest] = src
        cv2.imwrite(str(out_dir / f"{stem}.png"), small, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        records.append((src, stem, (h, w)))
    if not records:
        raise InputError(empty_message)
    h0, w0 = _common_size({str(src): hw for src, _, hw in records})
    s0 = staged_scale(h0, w0, max_image_size)
    size = (round(h0 * s0), round(w0 * s0))
    mask_dir = out_dir.parent / (out_dir.name + "_masks")
    staged = []
    for src, stem, (h, w) in records:
        name = f"{stem}.png"
        if (round(h * staged_scale(h, w, max_image_size)), round(w * staged_scale(h, w, max_image_size))) != size:
            # same camera at another resolution: bring it to the common size
            img = cv2.imread(str(out_dir / name), cv2.IMREAD_COLOR)
            cv2.imwrite(str(out_dir / name), _resize(img, size), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        mask_path = None
        if masks_dir is not None:
            src_mask = _mask_for(masks_dir, stem)
            try:
                check_image_file(src_mask)
            except ValueError as e:
                raise InputError(str(e)) from None
            m = cv2.imread(str(src_mask), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise InputError(f"{src_mask}: not a readable mask image")
            if abs((m.shape[1] / m.shape[0]) / (w / h) - 1.0) > ASPECT_TOLERANCE:
                raise InputError(f"{src_mask} is {m.shape[1]}x{m.shape[0]}, but its image {src} is {w}x{h}")
            mask_dir.mkdir(exist_ok=True)
            mask_path = mask_dir / name
            cv2.imwrite(str(mask_path), ((_resize(m, size, nearest=True) > 0) * 255).astype(np.uint8))
        staged.append(StagedImage(name, src, size[1] / w, mask_path))
    return StagedInput(out_dir, staged, size, (h0, w0), skipped, duplicates, video)


def stage_images(
    folder: str | Path, out_dir: Path, max_image_size: int = 1600, masks_dir: str | Path | None = None
) -> StagedInput:
    """Read every image of ``folder``, skipping (with a warning) what is not a readable image.

    Args:
        folder: the user's image folder (not modified).
        out_dir: where the staged PNGs go.
        max_image_size: longest side of the staged images in pixels (<= 0: keep).
        masks_dir: optional folder of object masks named like the images.
    Raises:
        InputError: no readable image, mixed aspect ratios, a missing or unreadable mask.
    """
    folder = Path(folder)
    files = list_image_files(folder)
    if not files:
        raise InputError(f"{folder}: the folder is empty")
    readable, skipped, stems = [], [], set()
    for path in files:
        ok = path.suffix.lower() in IMAGE_SUFFIXES and cv2.haveImageReader(str(path))
        if not ok:
            reason = "not an image file" if path.suffix.lower() not in IMAGE_SUFFIXES else "cannot be decoded"
            logger.warning("skipping %s: %s", path.name, reason)
            skipped.append({"file": path.name, "reason": reason})
            continue
        if path.stem in stems:
            raise InputError(f"{path.name}: another file has the same name stem {path.stem!r}; rename one")
        stems.add(path.stem)
        readable.append(path)

    focals = []

    def decoded() -> Iterator[tuple[str, str, np.ndarray]]:
        for path in readable:
            try:
                check_image_file(path)  # a truncated JPEG decodes half grey with only a libjpeg warning
            except ValueError as e:
                reason = str(e).split(": ", 1)[-1]
                logger.warning("skipping %s: %s", path.name, reason)
                skipped.append({"file": path.name, "reason": reason})
                continue
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:  # a valid header but a truncated or corrupt body
                logger.warning("skipping %s: cannot be decoded", path.name)
                skipped.append({"file": path.name, "reason": "cannot be decoded"})
                continue
            focals.append(exif_focal_px(path, max(img.shape[:2])))
            yield path.name, path.stem, img

    staged = _stage(decoded(), out_dir, max_image_size, Path(masks_dir) if masks_dir else None, skipped,
                    f"{folder}: none of its {len(files)} file(s) is a readable image")
    known = [f for f in focals if f is not None]
    if known:
        staged.exif_focal = float(np.median(known))
    return staged


def iter_video_frames(video: str | Path, every: int) -> Iterator[tuple[int, np.ndarray]]:
    """Every ``every``-th frame of a video as (frame index, BGR image), decoded with OpenCV.

    Raises:
        InputError: the file is missing or cannot be opened (at the first ``next``).
    """
    video = Path(video)
    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    if not video.is_file():
        raise InputError(f"{video}: no such video file")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise InputError(f"{video}: OpenCV cannot open this video")
    try:
        index = 0
        while cap.grab():  # grab without decoding the frames that are not kept
            if index % every == 0:
                ok, img = cap.retrieve()
                if ok and img is not None:
                    yield index, img
            index += 1
    finally:
        cap.release()


def stage_video(
    video: str | Path,
    out_dir: Path,
    every: int = 10,
    max_image_size: int = 1600,
    keep_dir: Path | None = None,
    masks_dir: str | Path | None = None,
) -> StagedInput:
    """Extract every ``every``-th frame of a video and stage it; optionally keep full-size copies.

    Frames are named ``frame_000120`` after their index in the video (masks for them
    use the same stems); ``keep_dir`` receives the full-size frames as PNG.
    """

    def frames() -> Iterator[tuple[int, str, np.ndarray]]:
        for index, img in iter_video_frames(video, every):
            stem = f"frame_{index:06d}"
            if keep_dir is not None:
                keep_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(keep_dir / f"{stem}.png"), img)
            yield index, stem, img

    return _stage(frames(), out_dir, max_image_size, Path(masks_dir) if masks_dir else None, [],
                  f"{video}: no frame could be decoded", Path(video).name)
