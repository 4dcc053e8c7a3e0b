"""Real car photos (kpn_core.car_photos): the crop policy's framing, and fetching them out of
Debian packages (locally built .deb files here: the real ones are 150 MB, fetched by `make demo`
and benchmarks/eval_sets.py)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest
from helpers import build_deb

from kpn_core.car_photos import CAR_PHOTOS, FRAMING_MARGIN, LICENCES, fetch_car_photos, framed_crop

needs_dpkg = pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")


def photo_bytes(name: str = "coffee") -> bytes:
    """A real photograph as JPEG bytes (scikit-image's), standing in for a package's photo."""
    from skimage import data

    ok, buf = cv2.imencode(".jpg", getattr(data, name)()[..., ::-1])
    assert ok
    return buf.tobytes()


def test_framed_crop_is_a_square_of_1_3_times_the_long_side_centred_on_the_box():
    assert framed_crop((100, 50, 200, 100)) == (70, -30, 260, 260)  # centre (200, 100), side 1.3 * 200
    assert framed_crop((10, 20, 40, 80), margin=0.0) == (-10, 20, 80, 80)


def test_the_framing_margin_is_the_renders_framing(tiny_car_dataset):
    """Renders at the default camera show a car's long side at about 1 / (1 + FRAMING_MARGIN)
    of the crop: the median over the session's rendered views (12, size +-15%) within 0.1."""
    from kpn_core.dataset import load_dataset

    sides = []
    for view in load_dataset(tiny_car_dataset).views.values():
        mask = cv2.imread(str(view.mask), cv2.IMREAD_GRAYSCALE) > 0
        ys, xs = np.nonzero(mask)
        sides.append(max(np.ptp(xs) + 1, np.ptp(ys) + 1) / mask.shape[1])
    assert abs(np.median(sides) - 1 / (1 + FRAMING_MARGIN)) < 0.1, sorted(sides)


def test_every_photo_has_its_own_file_name_a_licence_and_a_box():
    assert len({p.name for p in CAR_PHOTOS}) == len(CAR_PHOTOS)
    for p in CAR_PHOTOS:
        assert p.package in LICENCES and p.what and p.box[2] > 0 and p.box[3] > 0


@needs_dpkg
def test_fetch_takes_the_photos_out_of_their_packages_and_reuses_them(tmp_path, monkeypatch):
    photo = next(p for p in CAR_PHOTOS if p.package == "darknet")
    content = photo_bytes()
    debs = tmp_path / "debs"
    build_deb(debs, "darknet", {photo.path: content, "usr/share/darknet/data/other.jpg": b"not wanted"})
    out = tmp_path / "photos"
    entries = fetch_car_photos(out, debs=debs, photos=(photo,))
    assert sorted(f.name for f in out.iterdir()) == sorted([photo.name, "manifest.json"])  # nothing else kept
    assert (out / photo.name).read_bytes() == content
    assert entries == json.loads((out / "manifest.json").read_text())
    assert entries[0]["crop"] == list(framed_crop(photo.box)) and entries[0]["licence"] == LICENCES["darknet"]
    # A second call needs no package: no apt-get, no .deb
    monkeypatch.setattr(shutil, "which", lambda _: None)
    assert fetch_car_photos(out, photos=(photo,)) == entries
    # A list of photos that has changed since (another box) is fetched again
    moved = dataclasses.replace(photo, box=(460, 70, 240, 100))
    with pytest.raises(FileNotFoundError, match="darknet"):
        fetch_car_photos(out, photos=(moved,))
    assert fetch_car_photos(out, debs=debs, photos=(moved,))[0]["box"] == [460, 70, 240, 100]


@needs_dpkg
def test_fetch_leaves_a_folder_with_another_manifest_alone(tmp_path):
    photo = next(p for p in CAR_PHOTOS if p.package == "darknet")
    debs = tmp_path / "debs"
    build_deb(debs, "darknet", {photo.path: photo_bytes()})
    for text in ('{"format": "kpn-dataset"}', "not json"):
        (tmp_path / "mine").mkdir(exist_ok=True)
        (tmp_path / "mine" / "manifest.json").write_text(text)
        with pytest.raises(FileExistsError, match="not a car-photo manifest"):
            fetch_car_photos(tmp_path / "mine", debs=debs, photos=(photo,))
        assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["manifest.json"]
        assert (tmp_path / "mine" / "manifest.json").read_text() == text


@needs_dpkg
def test_fetch_names_what_it_cannot_have(tmp_path, monkeypatch):
    photo = next(p for p in CAR_PHOTOS if p.package == "darknet")
    debs = tmp_path / "debs"
    build_deb(debs, "darknet", {"usr/share/darknet/data/kite.jpg": photo_bytes()})
    with pytest.raises(FileNotFoundError, match="dog.jpg"):
        fetch_car_photos(tmp_path / "a", debs=debs, photos=(photo,))
    (debs / "darknet_2.0_all.deb").write_bytes(b"!<arch>\ntruncated")  # the newest: a damaged download
    with pytest.raises(FileNotFoundError, match="darknet_2.0_all.deb: not a readable Debian package"):
        fetch_car_photos(tmp_path / "a", debs=debs, photos=(photo,))
    monkeypatch.setattr(shutil, "which", lambda _: None)  # no apt-get on this machine
    with pytest.raises(FileNotFoundError, match="darknet: no .deb"):
        fetch_car_photos(tmp_path / "b", debs=tmp_path / "none", photos=(photo,))
    assert not (tmp_path / "b" / "manifest.json").exists()
