"""Torch-side loading of kpn datasets: image pairs with their geometry.

One code path for renders and SfM labels: everything comes from the dataset
format (kpn_core.dataset), so a real view is used exactly like a rendered one.
"""
from __future__ import annotations

import os
from collections.abc import Iterator

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import Sampler

from .augment import AugmentConfig, augment_view, view_rng
from .dataset import Dataset, View, load_dataset
from .geometry import orientation_points, project, relative_pose, scale_intrinsics, transform_points
from .image_files import check_image_file
from .photos import background_files

DECODED_CACHE_BYTES = 256 * 2**20


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB; raises ValueError naming the file if unreadable.

    Only regular files are read, and a truncated JPEG (which libjpeg would decode
    half grey with a warning) is refused (:func:`kpn_core.image_files.check_image_file`).
    """
    check_image_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """(H, W) bool silhouette (nonzero = object); raises ValueError naming the file."""
    check_image_file(path)
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ValueError(f"{path}: not a readable mask")
    return m > 0


def read_pixels(view: View) -> tuple[np.ndarray, np.ndarray]:
    """The stored (H, W, 3) uint8 RGB image and (H, W) bool mask of a view (all True without one)."""
    rgb = read_rgb(view.image)
    mask = read_mask(view.mask) if view.mask is not None else np.ones(rgb.shape[:2], bool)
    return rgb, mask


def load_view(
    view: View,
    size: int | None = None,
    augment: AugmentConfig | None = None,
    rng: np.random.Generator | None = None,
    backgrounds: list | None = None,
    pixels: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, Tensor]:
    """Image, mask and camera of one view as tensors, optionally resized to size x size.

    ``pixels``: the view's stored (image, mask) as :func:`read_pixels` returns them, when the
    caller already holds them (:class:`PairDataset` keeps small datasets decoded).

    With ``augment`` (and its generator ``rng``), the image is made by
    :func:`kpn_core.augment.augment_view`: a new photo from ``backgrounds`` behind the
    object, then camera effects. The mask and ``K`` are those of the stored view
    (resized), whatever the augmentation.

    Returns:
        ``image`` (3, S, S) float32 in [0, 1]; ``mask`` (S, S) float32 0/1 (all ones
        when the view has no mask); ``K`` (3, 3) float32 for the returned image;
        ``cam_from_world`` (4, 4) float32.
    """
    rgb, mask = read_pixels(view) if pixels is None else pixels
    K = torch.from_numpy(view.K)
    h, w = rgb.shape[:2]
    resize = size is not None and (h, w) != (size, size)
    if augment is not None and augment.active:
        if rng is None:
            raise ValueError("load_view: augment needs its generator rng")
        rgb = augment_view(rng, rgb, mask, (size, size) if resize else None, augment, backgrounds or [])
    elif resize:
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    if resize:
        mask = cv2.resize(mask.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST) > 0
        K = scale_intrinsics(K, size / w, size / h)
    return {
        "image": torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0),
        "mask": torch.from_numpy(mask.astype(np.float32)),
        "K": K.float(),
        "cam_from_world": torch.from_numpy(view.cam_from_world).float(),
    }


class PairDataset(TorchDataset):
    """Training pairs of a kpn dataset.

    Each item is a dict (shapes for one item; the DataLoader adds B):

    * ``image_a``, ``image_b``: (3, S, S) RGB in [0, 1]
    * ``mask_a``, ``mask_b``: (S, S) silhouettes
    * ``K_a``, ``K_b``: (3, 3) intrinsics of the returned images
    * ``cam_from_world_a``, ``cam_from_world_b``: (4, 4)
    * ``T_b_a``: (4, 4) camera-a to camera-b transform (``relative_pose``)
    * ``flag_a``, ``flag_b``: () orientation flags; ``onet_uv_a``, ``onet_uv_b``: (2, 2)
      projections of the front/back points. Meaningful when the world frame is the
      canonical object frame (renders); see ``canonical``.
    * ``landmarks_a``, ``landmarks_b``: (L, 3) landmarks in each camera frame (L = 0 if none)

    Index ``i`` is pair ``i % len(self)`` in epoch ``i // len(self)`` (what
    :class:`PairBatchSampler` yields), so the same pair looks different in every
    epoch when ``augment`` is given: view v of pair p in epoch e is made by
    ``view_rng(seed, e, p, v)`` (:mod:`kpn_core.augment`), a new background photo
    from ``backgrounds`` (default: the files of ``augment.backgrounds``) and camera
    effects. Geometry (masks, K, poses, landmarks) never changes. Without
    ``augment`` images are the stored ones, as they always were.
    """

    def __init__(
        self,
        data: Dataset | str | os.PathLike,
        size: int | None = None,
        pairs: list | None = None,
        augment: AugmentConfig | None = None,
        backgrounds: list | None = None,
        seed: int = 0,
    ):
        self.data = data if isinstance(data, Dataset) else load_dataset(data)
        self.size = size
        self.pairs = list(self.data.pairs if pairs is None else pairs)
        self.canonical = self.data.canonical_frame
        self._front_back = orientation_points(torch.float32)
        self.augment = augment if augment is not None and augment.active else None
        self.seed = int(seed)
        h, w = self.data.image_size
        # Decoded views are kept when all of them fit in DECODED_CACHE_BYTES (per loading process):
        # reading and checking two PNGs per view is a tenth of a small network's training step.
        self._decoded: dict[str, tuple[np.ndarray, np.ndarray]] | None = (
            {} if len(self.data.views) * h * w * 4 <= DECODED_CACHE_BYTES else None
        )
        self.backgrounds: list[str] = []
        if self.augment is not None:
            self.augment.validate()
            if self.augment.composites:
                files = background_files(self.augment.backgrounds) if backgrounds is None else backgrounds
                if not files:
                    raise ValueError(f"augment.backgrounds {self.augment.backgrounds!r}: no background files")
                self.backgrounds = [str(f) for f in files]
                no_mask = [v.id for v in self.data.views.values() if v.mask is None]
                if no_mask:
                    raise ValueError(
                        f"{self.data.root}: view {no_mask[0]} (and {len(no_mask) - 1} more) has no mask; "
                        "compositing backgrounds needs masks (use augment.backgrounds='none')"
                    )

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, view: View, tag: str, rng: np.random.Generator | None) -> dict[str, Tensor]:
        pixels = None
        if self._decoded is not None:
            pixels = self._decoded.get(view.id)
            if pixels is None:
                pixels = self._decoded[view.id] = read_pixels(view)
        v = load_view(view, self.size, self.augment, rng, self.backgrounds, pixels)
        T, K = v["cam_from_world"], v["K"]
        uv = project(transform_points(T, self._front_back), K)  # (2, 2)
        lm = (
            torch.zeros(0, 3)
            if view.landmarks is None
            else transform_points(T, torch.from_numpy(view.landmarks).float())
        )
        v.update(flag=(uv[0, 0] > uv[1, 0]).float(), onet_uv=uv, landmarks=lm)
        return {f"{k}_{tag}": x for k, x in v.items()}

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        if i < 0:
            raise IndexError(f"pair index {i} < 0")
        epoch, p = divmod(int(i), len(self.pairs))
        a, b = self.pairs[p]
        rngs = [None, None] if self.augment is None else [view_rng(self.seed, epoch, p, v) for v in (0, 1)]
        item = self._view(self.data.views[a], "a", rngs[0])
        item.update(self._view(self.data.views[b], "b", rngs[1]))
        T_b_a = relative_pose(
            torch.from_numpy(self.data.views[a].cam_from_world), torch.from_numpy(self.data.views[b].cam_from_world)
        )  # in float64, then stored as float32
        item["T_b_a"] = T_b_a.float()
        return item


def to_device(batch: dict[str, Tensor], device: torch.device, channels_last: bool) -> dict[str, Tensor]:
    """Move a batch to ``device``; images in NHWC memory order when asked."""
    out = {}
    for k, v in batch.items():
        v = v.to(device, non_blocking=True)
        if channels_last and v.ndim == 4:
            v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


class PairBatchSampler(Sampler[list[int]]):
    """Endless, deterministic batches of pair indices for one process.

    Epoch e is a permutation of all pairs drawn from ``seed + e``; process ``rank``
    of ``world_size`` takes every world_size-th index of it, and the tail that does
    not fill a batch on every process is dropped, so all processes take the same
    number of steps per epoch. Step s is batch ``s % per_epoch`` of epoch
    ``s // per_epoch``: starting at ``start_step`` reproduces a resumed run exactly.

    Indices carry their epoch: pair p of epoch e is yielded as ``e * num_pairs + p``
    (:class:`PairDataset` takes it modulo its length and draws that epoch's
    augmentation from e).
    """

    def __init__(
        self, num_pairs: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1, start_step: int = 0
    ):
        self.per_epoch = num_pairs // (batch_size * world_size)
        if self.per_epoch == 0:
            raise ValueError(
                f"the dataset has {num_pairs} pairs, fewer than one batch ({batch_size}) per process x {world_size}"
            )
        self.num_pairs, self.batch_size, self.seed = num_pairs, batch_size, seed
        self.rank, self.world_size, self.start_step = rank, world_size, start_step

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """This process's batches of one epoch."""
        g = torch.Generator().manual_seed(self.seed + epoch)
        perm = torch.randperm(self.num_pairs, generator=g).tolist()
        mine = [epoch * self.num_pairs + p for p in perm[self.rank :: self.world_size]]
        B = self.batch_size
        return [mine[i * B : (i + 1) * B] for i in range(self.per_epoch)]

    def __iter__(self) -> Iterator[list[int]]:
        epoch, position = divmod(self.start_step, self.per_epoch)
        while True:
            batches = self.epoch_batches(epoch)
            yield from batches[position:]
            epoch, position = epoch + 1, 0
