"""Load-time compositing and augmentation (kpn_core.augment, PairDataset(augment=...))."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from kpn_core.augment import AugmentConfig, camera_effects, colour_matrix, object_layer, view_rng
from kpn_core.config import to_dict
from kpn_core.data import PairBatchSampler, PairDataset, read_mask, read_rgb
from kpn_core.dataset import load_dataset
from kpn_core.photos import builtin_background_files

# compositing only: every view gets a photo, no camera effects
COMPOSITE_ONLY = dataclasses.replace(AugmentConfig.none(), backgrounds="builtin-train", background_prob=1.0)


def _u8(t: torch.Tensor) -> np.ndarray:
    """(3, H, W) [0, 1] tensor -> (H, W, 3) uint8."""
    return (t.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def test_compositing_keeps_object_pixels_and_fills_the_background(black_car_dataset):
    data = load_dataset(black_car_dataset)
    ds = PairDataset(data, size=None, augment=COMPOSITE_ONLY, seed=3)
    item = ds[0]
    view = data.views[ds.pairs[0][0]]
    stored, mask = read_rgb(view.image), read_mask(view.mask)
    img = _u8(item["image_a"])
    assert mask.sum() > 100 and (~mask).sum() > 1000
    np.testing.assert_array_equal(img[mask], stored[mask])  # the object is untouched
    assert (stored[~mask].max(axis=1) == 0).mean() > 0.95  # a render on black (but for edge coverage) ...
    assert (img[~mask].max(axis=1) > 0).mean() > 0.95  # ... now has a photo behind it
    np.testing.assert_array_equal(item["mask_a"].numpy() > 0, mask)  # geometry unchanged


def test_compositing_when_shrinking_is_premultiplied(black_car_dataset):
    """At 32 px from 64 px: fully covered pixels are the area-averaged object, edges blend."""
    data = load_dataset(black_car_dataset)
    view = data.views[data.pairs[0][0]]
    stored, mask = read_rgb(view.image), read_mask(view.mask)
    obj, alpha = object_layer(stored, mask, (32, 32))
    inside = alpha[..., 0] == 1.0
    edge = (alpha[..., 0] > 0) & (alpha[..., 0] < 1)
    assert inside.sum() > 20 and edge.sum() > 10
    ref = cv2.resize(stored.astype(np.float32) / 255, (32, 32), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(obj[inside], ref[inside], atol=1e-5)
    ds = PairDataset(data, size=32, augment=COMPOSITE_ONLY, seed=0)
    img = ds[0]["image_a"].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(img[inside], ref[inside], atol=0.5 / 255 + 1e-6)
    assert ds[0]["K_a"][0, 0] == pytest.approx(float(view.K[0, 0]) / 2)


def test_backgrounds_change_every_epoch_and_repeat_per_seed(black_car_dataset):
    ds = PairDataset(black_car_dataset, size=None, augment=AugmentConfig(), seed=1)
    n = len(ds)
    e0, e1 = ds[2]["image_a"], ds[2 + n]["image_a"]  # pair 2 in epochs 0 and 1
    outside = ds[2]["mask_a"] == 0
    assert (e0 - e1).abs()[:, outside].mean() > 0.05
    again = PairDataset(black_car_dataset, size=None, augment=AugmentConfig(), seed=1)
    for i in (2, 2 + n, 5 + 3 * n):
        a, b = ds[i], again[i]
        assert all(torch.equal(a[k], b[k]) for k in a)
    other = PairDataset(black_car_dataset, size=None, augment=AugmentConfig(), seed=2)
    assert not torch.equal(other[2]["image_a"], e0)
    assert not torch.equal(ds[2]["image_a"], ds[2]["image_b"])  # views draw independently
    # geometry is the same in every epoch
    for k in ("mask_a", "K_a", "T_b_a", "landmarks_b", "flag_a"):
        assert torch.equal(ds[2][k], ds[2 + n][k])


@pytest.mark.parametrize("size", [None, 32])
def test_decoded_views_give_the_same_items_as_reading_the_files(black_car_dataset, monkeypatch, size):
    """PairDataset keeps small datasets decoded; augmentation must neither see nor leave a difference.

    Every item over three epochs (each a new background and camera effects) equals the one read
    from the files, so nothing writes into the kept arrays.
    """
    import kpn_core.data as data

    kept = PairDataset(black_car_dataset, size=size, augment=AugmentConfig(), seed=3)
    assert kept._decoded is not None
    monkeypatch.setattr(data, "DECODED_CACHE_BYTES", 0)
    read = PairDataset(black_car_dataset, size=size, augment=AugmentConfig(), seed=3)
    assert read._decoded is None
    n = len(kept)
    for i in range(3 * n):
        a, b = kept[i], read[i]
        assert all(torch.equal(a[k], b[k]) for k in a), i
    assert len(kept._decoded) == len(kept.data.views)


def test_batches_do_not_depend_on_the_worker_count(black_car_dataset):
    ds = PairDataset(black_car_dataset, size=32, augment=AugmentConfig(), seed=0)

    def batches(workers: int, start: int) -> list[torch.Tensor]:
        sampler = PairBatchSampler(len(ds), 2, seed=0, start_step=start)
        loader = DataLoader(ds, batch_sampler=sampler, num_workers=workers)
        it = iter(loader)
        return [next(it)["image_a"] for _ in range(6)]

    plain = batches(0, 0)
    assert all(torch.equal(a, b) for a, b in zip(plain, batches(2, 0), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(plain[4:], batches(0, 4)[:2], strict=True))  # resume at step 4
    assert not torch.equal(plain[0], plain[4])  # steps 0 and 4 (epochs 0 and 1 of 4 batches)


def test_colour_matrix_closed_forms():
    np.testing.assert_allclose(colour_matrix(1.0, 0.0), np.eye(3), atol=1e-6)
    # saturation 0 maps every colour to its luma (Rec. 601 weights) on all channels
    grey = colour_matrix(0.0, 0.2)
    np.testing.assert_allclose(grey, np.tile([[0.299, 0.587, 0.114]], (3, 1)), atol=1e-5)
    # a hue rotation keeps luma, and a full turn is the identity
    rgb = np.random.default_rng(0).uniform(size=(100, 3)).astype(np.float32)
    luma = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    np.testing.assert_allclose(rgb @ colour_matrix(1.0, 0.3).T @ np.array([0.299, 0.587, 0.114]), luma, atol=1e-5)
    np.testing.assert_allclose(colour_matrix(1.0, 1.0), np.eye(3), atol=1e-5)


def _effects(cfg: AugmentConfig, img: np.ndarray, n: int) -> list[np.ndarray]:
    return [camera_effects(view_rng(0, 0, i, 0), img, cfg) for i in range(n)]


def test_brightness_noise_and_probability_ranges():
    off = AugmentConfig.none()
    flat = np.full((32, 32, 3), 0.5, np.float32)
    bright = dataclasses.replace(off, jitter_prob=1.0, brightness=0.2, contrast=0.0, saturation=0.0, hue=0.0)
    gains = np.array([o.mean() / 127.5 for o in _effects(bright, flat, 60)])
    assert gains.min() >= 0.8 - 0.01 and gains.max() <= 1.2 + 0.01  # gain in [1 - b, 1 + b]
    assert gains.min() < 0.9 and gains.max() > 1.1  # and it uses the range
    noisy = dataclasses.replace(off, noise_prob=1.0, noise_std=(0.02, 0.02))
    stds = [o.astype(np.float64).std() / 255 for o in _effects(noisy, flat, 5)]
    np.testing.assert_allclose(stds, 0.02, rtol=0.1)
    some_grey = dataclasses.replace(off, grey_prob=0.3)
    colour = np.random.default_rng(1).uniform(size=(8, 8, 3)).astype(np.float32)
    outs = _effects(some_grey, colour, 300)
    is_grey = np.array([(o[..., 0] == o[..., 1]).all() and (o[..., 1] == o[..., 2]).all() for o in outs])
    assert 0.22 < is_grey.mean() < 0.38  # 300 draws at p = 0.3: 3.8 standard deviations either side
    u8 = (colour * 255 + 0.5).astype(np.uint8)
    grey = next(o for o, g in zip(outs, is_grey, strict=True) if g)
    np.testing.assert_array_equal(grey[..., 0], cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY))
    for o, g in zip(outs, is_grey, strict=True):
        if not g:
            np.testing.assert_array_equal(o, u8)  # nothing else was switched on


def test_blur_and_jpeg():
    off = AugmentConfig.none()
    noise = np.random.default_rng(2).uniform(size=(32, 32, 3)).astype(np.float32)
    u8 = (noise * 255 + 0.5).astype(np.uint8)
    blurred = camera_effects(view_rng(0, 0, 0, 0), noise, dataclasses.replace(off, blur_prob=1.0, blur_sigma=(1, 1)))
    ref = cv2.GaussianBlur(noise, (7, 7), 1.0, borderType=cv2.BORDER_REFLECT_101)
    np.testing.assert_allclose(blurred / 255.0, ref, atol=0.6 / 255)
    assert blurred.std() < 0.5 * u8.std()
    jpeg = camera_effects(view_rng(0, 0, 0, 0), noise, dataclasses.replace(off, jpeg_prob=1.0, jpeg_quality=(40, 40)))
    _, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 40])
    np.testing.assert_array_equal(jpeg, cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    assert np.abs(jpeg.astype(int) - u8).mean() > 5  # noise does not survive quality 40


def test_config_round_trip_and_validation():
    cfg = AugmentConfig(background_scale=(0.5, 0.9), jpeg_quality=(20, 60))
    assert AugmentConfig.from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg
    assert not AugmentConfig.none().active and AugmentConfig().active and AugmentConfig().composites
    for change, culprit in [
        ({"grey_prob": 1.5}, "grey_prob"),
        ({"background_scale": (0.9, 0.5)}, "background_scale"),
        ({"jpeg_quality": (20.5, 60)}, "jpeg_quality"),
        ({"noise_std": (0.0, 0.9)}, "noise_std"),
        ({"hue": -0.1}, "hue"),
        ({"backgrounds": ""}, "backgrounds"),
    ]:
        with pytest.raises(ValueError, match=culprit):
            dataclasses.replace(cfg, **change).validate()
    with pytest.raises(ValueError, match="unknown AugmentConfig keys"):
        AugmentConfig.from_dict({"colour": 1})


def test_compositing_needs_masks_and_files(tmp_path, black_car_dataset):
    from helpers import write_tiny_dataset

    root = write_tiny_dataset(tmp_path / "t")
    (root / "views.jsonl").write_text(
        "".join(
            json.dumps({**json.loads(line), "mask": None}) + "\n"
            for line in (root / "views.jsonl").read_text().splitlines()
        )
    )
    with pytest.raises(ValueError, match="has no mask"):
        PairDataset(root, augment=AugmentConfig())
    PairDataset(root, augment=dataclasses.replace(AugmentConfig(), backgrounds="none"))  # effects only: fine
    with pytest.raises(FileNotFoundError, match="nowhere"):
        nowhere = dataclasses.replace(AugmentConfig(), backgrounds=str(tmp_path / "nowhere"))
        PairDataset(black_car_dataset, augment=nowhere)
    assert builtin_background_files()  # the default pool is installed with scikit-image
