"""kpn finetune --real: starts from the base weights, votes or freezes the O-Net, adapts to a new domain."""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import tiny_config, write_tiny_dataset
from safetensors.torch import load_file

from kpn_core.checkpoint import SHIPPED_MODEL, read_header, save_model
from kpn_core.cli import main as kpn_main
from kpn_core.config import ModelConfig, to_dict, validate_config
from kpn_core.dataset import load_dataset
from kpn_core.dataset_writer import DatasetWriter, view_record
from kpn_core.finetune import adapt_batchnorm, finetune, finetune_config
from kpn_core.model import KeypointNet
from kpn_core.predict import Detector
from kpn_core.train import train

# The 32 px model trained on black (shipped before the 64 px photo model): the learning test's
# base, four times cheaper per step than the shipped default and measured with it (below).
BASE_MODEL = Path(__file__).resolve().parents[1] / "kpn_core" / "models" / "car32-black.safetensors"


def as_sfm_labels(src: Path, out: Path) -> Path:
    """The same views as SfM labels would give them: source "sfm", no canonical frame, no landmarks."""
    data = load_dataset(src)
    meta = {k: v for k, v in data.meta.items() if k not in ("format", "version")}
    meta.update(source="sfm", canonical_frame=False, landmark_names=[])
    with DatasetWriter(out, meta) as w:
        for v in data.views.values():
            image = f"images/{v.id}.png"
            shutil.copy(v.image, w.path(image))
            mask = None
            if v.mask is not None:
                mask = f"masks/{v.id}.png"
                shutil.copy(v.mask, w.path(mask))
            w.add_view(view_record(v.id, image, mask, v.K, v.cam_from_world, v.object))
        for a, b in data.pairs:
            w.add_pair(a, b)
    return out


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny 'render-trained' model and a tiny SfM-style dataset."""
    root = tmp_path_factory.mktemp("ft")
    renders = write_tiny_dataset(root / "renders")
    result = train(tiny_config(steps=4), renders, root / "base", progress=False, threads=1)
    return result.model_path, as_sfm_labels(renders, root / "real")


def test_config_starts_from_the_model_and_freezes_its_onet(base):
    model_path, _ = base
    assert finetune_config(model_path).onet_mode == "joint"  # the default votes the flags (below)
    cfg = finetune_config(model_path, steps=7, lr=3e-5, batch_size=2, onet="frozen")
    assert cfg.init_checkpoint == cfg.onet_checkpoint == str(model_path)
    assert cfg.onet_mode == "pretrained" and not cfg.supervised and cfg.flag_switch_fraction == 0.0
    assert (cfg.steps, cfg.lr, cfg.batch_size) == (7, 3e-5, 2)
    assert to_dict(cfg.model) == to_dict(tiny_config().model) | {"use_onet": True}


def test_finetune_changes_the_keypoint_net_and_keeps_the_onet(base, tmp_path):
    model_path, real = base
    result = finetune(model_path, real, tmp_path / "ft", val_dir=real, progress=False, threads=1,
                      cfg=finetune_config(model_path, steps=6, batch_size=2, num_workers=0, onet="frozen"))
    assert result.step == 6 and [v["step"] for v in result.val_history][0] == 0
    before, after = load_file(str(model_path)), load_file(str(result.model_path))
    onet = [k for k in before if k.startswith("onet.")]
    assert onet and all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in onet)
    assert any(not np.array_equal(before[k].numpy(), after[k].numpy()) for k in before if k.startswith("backbone."))


def test_finetuned_model_takes_the_fine_tuning_camera_as_its_own(base, tmp_path):
    """Training reads depths in each view's camera, so the Detector must move them from the fine-tuning
    camera's lens, not the renderer's: the model file records that camera at the network's size."""
    model_path, real = base
    data = load_dataset(real)
    result = finetune(model_path, real, tmp_path / "ft", progress=False, threads=1,
                      cfg=finetune_config(model_path, steps=2, batch_size=2, num_workers=0, onet="frozen"))
    size = tiny_config().model.image_size
    (h, w), K = data.image_size, next(iter(data.views.values())).K
    expected = K * np.array([[size / w], [size / h], [1.0]])  # fx, cx scale with width; fy, cy with height
    expected[0, 2] = (K[0, 2] + 0.5) * size / w - 0.5  # pixel-centre convention (geometry.scale_intrinsics)
    expected[1, 2] = (K[1, 2] + 0.5) * size / h - 0.5
    np.testing.assert_allclose(Detector.from_checkpoint(result.model_path).K_model, expected, atol=1e-5)


def test_the_shipped_model_finetunes_anywhere_without_its_background_pool(base, tmp_path, monkeypatch):
    """The shipped model was trained compositing photos from its run's pool/train, a path relative to
    where that run was: `kpn finetune` without --ckpt starts from it in any folder, composites nothing
    behind real pairs, and keeps the camera-side augmentation."""
    _, real = base
    base_augment = read_header(SHIPPED_MODEL)[1]["train_config"]["augment"]
    assert base_augment["backgrounds"] != "none"  # what failed: a folder that is not here
    cfg = finetune_config(SHIPPED_MODEL)
    assert not cfg.augment.composites and cfg.augment.jitter_prob == base_augment["jitter_prob"] > 0
    monkeypatch.chdir(tmp_path)
    rc = kpn_main(["finetune", "--real", str(real), "--out", "ft", "--steps", "2", "--batch", "2", "--workers", "0",
                   "--onet", "frozen", "--threads", "1", "--no-progress"])  # fmt: skip
    assert rc == 0 and (tmp_path / "ft" / "model.safetensors").is_file()


def test_vote_trains_the_onet_on_voted_frames_and_leaves_nothing_behind(base, tmp_path):
    model_path, real = base
    cfg = finetune_config(model_path, steps=4, batch_size=2, num_workers=0, onet="vote")
    assert cfg.onet_mode == "joint" and cfg.onet_checkpoint is None and cfg.flag_switch_fraction == 1.0
    result = finetune(model_path, real, tmp_path / "ft", progress=False, threads=1, cfg=cfg)
    assert result.step == 4
    before, after = load_file(str(model_path)), load_file(str(result.model_path))
    assert any(not np.array_equal(before[k].numpy(), after[k].numpy()) for k in before if k.startswith("onet."))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ft"]  # the voted copy of the data is gone
    with pytest.raises(ValueError, match="onet must be one of frozen, vote"):
        finetune_config(model_path, onet="learn")


def test_vote_trains_a_classifier_onet_too(base, tmp_path):
    """The shipped default's O-Net kind: voted flags reach its cross-entropy, and only the voted run learns."""
    _, real = base
    classifier = dataclasses.replace(tiny_config().model, onet_kind="classifier", onet_widths=(4, 8))
    renders = write_tiny_dataset(tmp_path / "renders")
    model_path = train(tiny_config(steps=4, model=classifier), renders, tmp_path / "base", progress=False,
                       threads=1).model_path  # fmt: skip
    cfg = finetune_config(model_path, steps=4, batch_size=2, num_workers=0, onet="vote")
    result = finetune(model_path, real, tmp_path / "ft", progress=False, threads=1, cfg=cfg)
    before, after = load_file(str(model_path)), load_file(str(result.model_path))
    onet = [k for k in before if k.startswith("onet.fc.")]
    assert onet and any(not np.array_equal(before[k].numpy(), after[k].numpy()) for k in onet)


def test_finetune_of_another_network_shape_names_the_difference(base, tmp_path):
    _, real = base
    other = save_model(tmp_path / "other", KeypointNet(ModelConfig(image_size=16, channels=8, onet_channels=4,
                                                                     dilations=(1, 2), num_keypoints=4)))
    cfg = finetune_config(other, steps=2, batch_size=2, num_workers=0)
    cfg = type(cfg)(**{**cfg.__dict__, "model": tiny_config().model})  # a run whose network differs from the file's
    with pytest.raises(ValueError, match="differs from this run's in channels"):
        finetune(other, real, tmp_path / "ft", cfg=cfg, progress=False)


def test_cli_finetunes_and_reports_errors(base, tmp_path, capsys):
    model_path, real = base
    args = ["finetune", "--real", str(real), "--ckpt", str(model_path.parent), "--out", str(tmp_path / "ft"),
            "--steps", "3", "--batch", "2", "--workers", "0", "--threads", "1", "--no-progress", "--val", str(real)]
    assert kpn_main(args) == 0
    assert "(step 3); held-out median rotation error" in capsys.readouterr().out
    assert kpn_main(args[:4] + [str(tmp_path / "nothing")] + args[5:]) == 2
    assert "no model file there" in capsys.readouterr().err


@pytest.mark.parametrize("trainable", ["heads", "bn"])
def test_trainable_parts_are_the_only_ones_that_change(base, tmp_path, trainable):
    model_path, real = base
    cfg = finetune_config(model_path, steps=4, batch_size=2, num_workers=0, trainable=trainable, lr=1e-2,
                          onet="frozen")
    result = finetune(model_path, real, tmp_path / "ft", cfg=cfg, progress=False, threads=1)
    before, after = load_file(str(model_path)), load_file(str(result.model_path))
    changed = {k for k in before if not np.array_equal(before[k].numpy(), after[k].numpy())}
    if trainable == "heads":
        assert changed and all(k.startswith(("logit_head.", "depth_head.")) for k in changed), changed
    else:  # BatchNorm scales, shifts and statistics only; no convolution weight moves
        model = KeypointNet(finetune_config(model_path).model)
        bn = {f"{n}.{p}" for n, m in model.named_modules() if isinstance(m, torch.nn.BatchNorm2d)
              for p in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")}
        assert changed and changed <= bn, changed - bn
    with pytest.raises(ValueError, match="trainable must be"):
        validate_config(finetune_config(model_path, trainable="some"))


def test_adapt_batchnorm_changes_only_batchnorm_statistics(base, tmp_path):
    model_path, real = base
    out = adapt_batchnorm(model_path, real, tmp_path / "adabn.safetensors", batches=3, batch_size=2)
    before, after = load_file(str(model_path)), load_file(str(out))
    changed = {k for k in before if not np.array_equal(before[k].numpy(), after[k].numpy())}
    assert changed and all(k.endswith(("running_mean", "running_var", "num_batches_tracked")) for k in changed)
    assert not any(k.startswith("onet.") for k in changed)


# The learning test's bar: fine-tuning the 32 px base model on a wider field of view, relabelled as SfM
# labels, cuts the held-out median and mean rotation errors by at least this much. Measured with the
# O-Net frozen: median 30.4 -> 22.7 deg (25 %) in 200 steps; mean cut 9-14 % (the flips stay), which is
# why the default votes the flags (docs/training.md: 48 % / 57 % cut in benchmarks/finetune.py).
# With the vote (this test's data, held-out median / mean every 40 steps): 25.6 / 59.6 at step 0,
# 14.2 / 46.8, 12.1 / 42.6, 10.7 / 38.4 at 120 (cuts 58 % / 36 %), 9.5 / 34.1, 9.8 / 36.2 at 200:
# FINETUNE_STEPS = 120 keeps both cuts about twice the bar at 60 % of the time.
FINETUNE_STEPS = 120
MIN_MEDIAN_CUT = 0.15
MIN_MEAN_CUT = 0.2


@pytest.mark.slow
def test_finetuning_on_sfm_style_labels_cuts_the_held_out_error(tmp_path):
    from kpn_core.render import PLAIN_LOOK, render_dataset
    from sfm_labels.export import relabel_as_sfm

    sets = {}
    for split, seed, n in (("train", 900, 24), ("val", 901, 12)):
        raw = render_dataset(tmp_path / f"{split}_r", category="car", models=n, pairs_per_model=8, size=32, seed=seed,
                             fov_deg=24.0, backgrounds="none", progress=False, **PLAIN_LOOK)
        sets[split] = relabel_as_sfm(raw, tmp_path / f"{split}_sfm", seed=seed)
    assert load_dataset(sets["val"]).meta["source"] == "sfm" and not load_dataset(sets["val"]).canonical_frame
    cfg = finetune_config(BASE_MODEL, steps=FINETUNE_STEPS, batch_size=8, num_workers=0, val_every=FINETUNE_STEPS,
                          checkpoint_every=FINETUNE_STEPS, val_pairs=96)
    result = finetune(BASE_MODEL, sets["train"], tmp_path / "ft", val_dir=sets["val"], cfg=cfg, progress=False,
                      threads=1)
    first, last = result.val_history[0], result.val_history[-1]
    assert first["step"] == 0 and last["step"] == cfg.steps
    print(f"held-out median {first['median_deg']:.1f} -> {last['median_deg']:.1f} deg, "
          f"mean {first['mean_deg']:.1f} -> {last['mean_deg']:.1f}")
    assert last["median_deg"] <= (1 - MIN_MEDIAN_CUT) * first["median_deg"], (first, last)
    assert last["mean_deg"] <= (1 - MIN_MEAN_CUT) * first["mean_deg"], (first, last)  # the flips too (--onet vote)
