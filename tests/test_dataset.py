"""Dataset format v1: round trip, validation messages naming file and line, atomic writing."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from kpn_core.data import PairDataset
from kpn_core.dataset import DatasetError, load_dataset
from kpn_core.dataset_writer import DatasetWriter, view_record
from kpn_core.geometry import intrinsics_from_fov, look_at, relative_pose

META = {"image_size": [16, 16], "category": "car", "source": "render", "landmark_names": ["a", "b"], "seed": 0}


def cam(eye) -> np.ndarray:
    t = torch.tensor(eye, dtype=torch.float64)
    return look_at(t, torch.zeros(3, dtype=torch.float64), torch.tensor([0, 0, 1.0], dtype=torch.float64)).numpy()


def write_small(out: Path) -> Path:
    K = intrinsics_from_fov(20, 16, 16).numpy()
    rgb = np.full((16, 16, 3), 128, np.uint8)
    mask = np.zeros((16, 16), np.uint8)
    mask[4:12, 4:12] = 255
    with DatasetWriter(out, META) as w:
        for i, eye in enumerate([[7, 0, 1], [0, 7, 2], [-5, -5, 3]]):
            w.write_image(f"images/{i}.png", rgb)
            w.write_image(f"masks/{i}.png", mask)
            w.add_view(view_record(f"v{i}", f"images/{i}.png", f"masks/{i}.png", K, cam(eye), "obj0",
                                   np.array([[1, 0, 0], [0, 1, 0.5]]), source_image=f"frame{i}.png"))
        w.add_pair("v0", "v1")
        w.add_pair("v1", "v2")
    return out


def test_round_trip(tmp_path):
    ds = load_dataset(write_small(tmp_path / "ds"))
    assert ds.image_size == (16, 16) and ds.meta["format"] == "kpn-dataset" and ds.meta["version"] == 1
    assert ds.pairs == [("v0", "v1"), ("v1", "v2")]
    v = ds.views["v2"]
    assert v.landmarks.shape == (2, 3) and v.extra == {"source_image": "frame2.png"}
    np.testing.assert_allclose(v.cam_from_world, cam([-5, -5, 3]))


def test_pair_dataset_geometry(tmp_path):
    ds = PairDataset(write_small(tmp_path / "ds"), size=8)
    item = ds[0]
    assert item["image_a"].shape == (3, 8, 8) and item["mask_a"].shape == (8, 8)
    expected = relative_pose(torch.from_numpy(cam([7, 0, 1])), torch.from_numpy(cam([0, 7, 2]))).float()
    torch.testing.assert_close(item["T_b_a"], expected)
    # Resizing 16 -> 8 halves the focal length.
    assert item["K_a"][0, 0].item() == pytest.approx(intrinsics_from_fov(20, 16, 16)[0, 0].item() / 2, rel=1e-6)
    assert item["landmarks_a"].shape == (2, 3) and (item["landmarks_a"][:, 2] > 0).all()


def _corrupt_view(root: Path, line: int, mutate) -> None:
    lines = (root / "views.jsonl").read_text().splitlines()
    rec = json.loads(lines[line - 1])
    mutate(rec)
    lines[line - 1] = json.dumps(rec)
    (root / "views.jsonl").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r.pop("K"), "missing key 'K'"),
        (lambda r: r.__setitem__("K", [[1, 0], [0, 1]]), r"K must have shape \[3, 3\]"),
        (lambda r: r["cam_from_world"][0].__setitem__(3, float("nan")), "non-finite"),
        (lambda r: r["cam_from_world"][0].__setitem__(0, 2.0), "not a rotation"),
        (lambda r: r.__setitem__("image", "images/nope.png"), "image file"),
        (lambda r: r.__setitem__("landmarks", [[0, 0, 0]]), "1 landmarks, but meta.json names 2"),
        (lambda r: r.__setitem__("id", "v0"), "duplicate view id"),
    ],
)
def test_malformed_view_names_file_and_line(tmp_path, mutate, message):
    root = write_small(tmp_path / "ds")
    _corrupt_view(root, 2, mutate)
    with pytest.raises(DatasetError, match=message) as e:
        load_dataset(root)
    assert "views.jsonl:2" in str(e.value)


def test_bad_json_and_pairs_and_meta(tmp_path):
    root = write_small(tmp_path / "ds")
    with (root / "pairs.jsonl").open("a") as f:
        f.write('{"a": "v0", "b": "missing"}\n')
    with pytest.raises(DatasetError, match=r"pairs.jsonl:3: b = 'missing' is not a view id"):
        load_dataset(root)
    (root / "pairs.jsonl").write_text("{not json\n")
    with pytest.raises(DatasetError, match=r"pairs.jsonl:1: invalid JSON"):
        load_dataset(root)
    meta = json.loads((root / "meta.json").read_text())
    meta["version"] = 2
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="version 2 is not supported"):
        load_dataset(root)
    with pytest.raises(DatasetError, match="not a dataset directory"):
        load_dataset(tmp_path / "nothing")


def test_writer_is_atomic(tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError), DatasetWriter(out, META) as w:
        w.write_image("images/0.png", np.zeros((16, 16, 3), np.uint8))
        raise RuntimeError("interrupted")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # the temporary directory is gone too
    write_small(out)
    with pytest.raises(FileExistsError):
        DatasetWriter(out, META)


def test_writer_refuses_to_publish_invalid_dataset(tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(DatasetError, match="no views"), DatasetWriter(out, META):
        pass
    assert not out.exists()


def test_overwrite_replaces_only_when_complete(tmp_path):
    out = write_small(tmp_path / "ds")
    with pytest.raises(RuntimeError), DatasetWriter(out, META, overwrite=True):
        raise RuntimeError("interrupted")
    assert len(load_dataset(out).views) == 3  # the old dataset is untouched


def test_symlinks_inside_the_folder_are_followed_and_out_of_it_refused(tmp_path):
    """A dataset reached through a linked folder loads; a linked sub-folder is resolved, and
    loads only if it stays inside (load_dataset skips resolving paths without links)."""
    root = write_small(tmp_path / "ds")
    (tmp_path / "via").symlink_to(root)
    assert len(load_dataset(tmp_path / "via").views) == 3

    (root / "images").rename(root / "stored")
    (root / "images").symlink_to(root / "stored")  # inside: fine
    assert load_dataset(root).views["v0"].image == root / "images" / "0.png"

    outside = tmp_path / "outside"
    (root / "stored").rename(outside)
    (root / "images").unlink()
    (root / "images").symlink_to(outside)
    with pytest.raises(DatasetError, match=r"views\.jsonl:1: image path 'images/0.png' resolves outside"):
        load_dataset(root)

