"""What ``sfm-labels build`` takes: :class:`BuildConfig` and the checks made before any work.

The CLI's defaults are the config's; :meth:`BuildConfig.validate` refuses bad values and
outputs that overlap the inputs (:func:`check_apart`: the user's input is only read).
sfm_labels.pipeline runs the build.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from kpn_core.config import ModelConfig
from kpn_core.files import paths_overlap

from . import export
from . import gates as G
from . import images as I
from . import reconstruct as R
from . import views as V
from .camera import CAMERA_MODELS


@dataclass
class BuildConfig:
    """Everything ``sfm-labels build`` takes; the CLI's defaults are these.

    Attributes:
        images: input image folder; with ``video``, where the extracted frames are kept.
        out: output dataset directory.
        video: input video file (frames extracted every ``every`` frames).
        masks: folder of object masks named like the images (nonzero = object).
        mapper: ``incremental`` (COLMAP) or ``global`` (GLOMAP).
        size: side of the stored square views in pixels.
        camera_model: COLMAP camera model shared by all images.
        focal: known focal length in pixels of the input images (held fixed), or None.
        max_image_size: longer side of the images SfM works on (<= 0: full size).
        pairs: ``all``, ``sequential`` or N (views at most N apart).
        threads: CPU threads for COLMAP (None: all cores).
        category, object_id: dataset labels (object_id defaults to the input's name).
        timeout: seconds allowed per COLMAP stage.
        work: keep COLMAP's workspace here (default: a temporary folder, deleted).
        force: replace an existing ``out`` (only once the new dataset is complete).
        margin: crop padding around the object, fraction of its size per side.
        mask_features: with masks, where features are extracted: ``always`` inside the
            masks only; ``never`` everywhere; ``auto`` everywhere first, and inside the masks
            only when the raw matches show a still background (an object moved before a
            fixed camera: the motion or mixed-motion gate would refuse), since a moving
            camera's background is static in the world and helps SfM.
        mask_erode_px: feature masks are the masks shrunk by this many staged pixels
            (keypoints on the silhouette mix in the background).
    """

    out: Path
    images: Path | None = None
    video: Path | None = None
    every: int = 10
    masks: Path | None = None
    mapper: str = "incremental"
    size: int = ModelConfig().image_size
    camera_model: str = "SIMPLE_RADIAL"
    focal: float | None = None
    max_image_size: int = 1600
    pairs: str = "all"
    threads: int | None = None
    category: str = "object"
    object_id: str | None = None
    timeout: float = R.DEFAULT_TIMEOUT_S
    work: Path | None = None
    force: bool = False
    margin: float = V.DEFAULT_MARGIN
    seed: int = 0
    mask_erode_px: int = 2
    mask_features: str = "auto"
    gates: G.GateConfig = field(default_factory=G.GateConfig)

    def validate(self) -> None:
        """Raise InputError / FileExistsError naming the bad argument."""
        if self.images is None and self.video is None:
            raise I.InputError("give --images DIR or --video FILE")
        if self.video is None and not Path(self.images).is_dir():
            raise I.InputError(f"--images {self.images}: not a directory")
        if self.masks is not None and not Path(self.masks).is_dir():
            raise I.InputError(f"--masks {self.masks}: not a directory")
        if self.mask_features not in ("auto", "always", "never"):
            raise I.InputError(f"--mask-features must be auto, always or never, got {self.mask_features!r}")
        if self.mapper not in ("incremental", "global"):
            raise I.InputError(f"--mapper must be incremental or global, got {self.mapper!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise I.InputError(f"--camera-model {self.camera_model!r} is not one of {', '.join(CAMERA_MODELS)}")
        if not 8 <= self.size <= MAX_SIZE:
            raise I.InputError(f"--size must be in [8, {MAX_SIZE}], got {self.size}")
        if not (math.isfinite(self.margin) and 0 <= self.margin <= MAX_MARGIN):
            raise I.InputError(
                f"--margin must be in [0, {MAX_MARGIN:g}] (a fraction of the object's size), got {self.margin}"
            )
        if not self.timeout > 0:
            raise I.InputError(f"--timeout must be positive, got {self.timeout}")
        if self.focal is not None and not self.focal > 0:
            raise I.InputError(f"--focal must be positive, got {self.focal}")
        if 0 < self.max_image_size < 64:
            raise I.InputError(f"--max-image-size must be at least 64 (or 0 for full size), got {self.max_image_size}")
        if self.every < 1:
            raise I.InputError(f"--every must be at least 1, got {self.every}")
        if self.threads is not None and self.threads < 1:
            raise I.InputError(f"--threads must be at least 1, got {self.threads}")
        try:
            export.parse_pairs(str(self.pairs))
        except ValueError as e:
            raise I.InputError(str(e)) from None
        if self.video is not None and not Path(self.video).is_file():
            raise I.InputError(f"--video {self.video}: no such video file")
        inputs = {"--video": self.video, "--masks": self.masks}
        if self.video is None:
            inputs["--images"] = self.images
        outputs = {"--out": self.out, "--work": self.work}
        if self.video is not None:
            outputs["--images"] = self.images  # receives the frames
        check_apart(inputs, outputs)
        if self.work is not None and paths_overlap(Path(self.work), Path(self.out)):
            raise I.InputError(f"--work {self.work} overlaps --out {self.out}: give them separate folders")
        if os.path.lexists(self.out) and not self.force:
            raise FileExistsError(f"{self.out} already exists (pass --force to replace it)")
        images = None if self.images is None else Path(self.images)
        if self.video is not None and images is not None and images.is_dir() and any(images.iterdir()):
            raise I.InputError(f"--images {images}: with --video it receives the frames, so it must be empty or new")


MAX_MARGIN = 3.0  # crop padding per side; beyond it the object is a speck in a view of background
MAX_SIZE = 4096


def check_apart(inputs: dict[str, Path | None], outputs: dict[str, Path | None]) -> None:
    """Refuse an output (folder or file) that is, contains or lies inside an input.

    The user's input is read-only: ``--work P --images P/images`` (COLMAP's usual
    layout) would otherwise stage resized copies over the original photos.

    Raises:
        InputError: naming both flags.
    """
    for oname, o in outputs.items():
        if o is None:
            continue
        for iname, i in inputs.items():
            if i is not None and paths_overlap(Path(o), Path(i)):
                raise I.InputError(
                    f"{oname} {o} overlaps {iname} {i}: inputs are only read, so outputs must lie outside them "
                    f"(and not contain them)"
                )
