"""The background photo pool (kpn_core.backgrounds), built from scikit-image's photos: no download."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from helpers import build_deb

from kpn_core.backgrounds import (
    HELDOUT_FRACTION,
    MAX_SIDE,
    build_pool,
    fetch,
    group_key,
    is_heldout,
    photo_verdict,
    pool_files,
)
from kpn_core.cli import main as kpn
from kpn_core.photo_sources import DEBIAN_SOURCES, Candidate, dep5_licences, file_licence, skimage_candidates


def _figure(size=(600, 800)) -> np.ndarray:
    """A documentation-style figure: white page, black lines and a few flat boxes."""
    img = np.full((*size, 3), 255, np.uint8)
    for k in range(10):
        cv2.line(img, (20 + 70 * k, 30), (40 + 60 * k, 560), (0, 0, 0), 2)
    cv2.rectangle(img, (100, 100), (300, 250), (30, 120, 200), -1)
    return img


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pool")
    photos = skimage_candidates()
    assert len(photos) >= 10
    extra = tmp / "extra"
    extra.mkdir()
    cv2.imwrite(str(extra / "figure.png"), _figure())
    cv2.imwrite(str(extra / "icon.png"), np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    shutil.copy(photos[1].path, extra / "copy.png")  # the same file under another name
    chelsea = cv2.imread(str(photos[1].path))
    cv2.imwrite(str(extra / "smaller.jpg"), cv2.resize(chelsea, None, fx=0.7, fy=0.7))  # a near-duplicate
    more = [
        Candidate(extra / n, "test", f"extra/{n}", "CC0") for n in ("figure.png", "icon.png", "copy.png", "smaller.jpg")
    ]
    manifest = build_pool(tmp / "bg", photos + more)
    return tmp / "bg", manifest, photos


def test_pool_keeps_photos_drops_figures_and_duplicates(pool):
    root, manifest, photos = pool
    why = {r["path"]: r["why"] for r in manifest["rejected"]}
    assert why["extra/figure.png"].startswith(("flat", "white", "one colour"))
    assert why["extra/icon.png"].startswith("small")
    assert why["extra/copy.png"] == "same file as another"
    assert why["extra/smaller.jpg"].startswith("near-duplicate")
    kept = {f["path"] for f in manifest["files"]}
    for name in ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "camera.png"):
        assert f"skimage/data/{name}" in kept
    for f in manifest["files"]:
        img = cv2.imread(str(root / f["file"]))
        assert img is not None and min(img.shape[:2]) <= MAX_SIDE and list(img.shape[1::-1]) == f["stored_size"]
        assert f["licence"] and f["package"] == "scikit-image"
        assert f["split"] == ("heldout" if is_heldout(f["group"]) else "train")
    assert (root / "contact-sheet.jpg").is_file()
    assert json.loads((root / "manifest.json").read_text()) == manifest


def test_split_is_by_group_fixed_and_separate(pool):
    root, manifest, _ = pool
    train, held = pool_files(root, "train"), pool_files(root, "heldout")
    assert train and not set(train) & set(held)
    assert len(train) + len(held) == len(manifest["files"])
    assert sorted(p.parent.name for p in held) == ["heldout"] * len(held)
    groups = {}
    for f in manifest["files"]:
        groups.setdefault(f["group"], set()).add(f["split"])
    assert all(len(s) == 1 for s in groups.values())
    # the stereo pair is one group, so both images fall on the same side
    assert group_key("scikit-image", "skimage/data/motorcycle_left.png") == group_key(
        "scikit-image", "skimage/data/motorcycle_right.png"
    )
    # the rule is a fixed function of names: about HELDOUT_FRACTION of many groups
    frac = np.mean([is_heldout(f"pkg:dir/scene{i}") for i in range(4000)])
    assert abs(frac - HELDOUT_FRACTION) < 0.025  # 4000 draws: 4 standard deviations
    with pytest.raises(FileExistsError):
        build_pool(root, [])
    with pytest.raises(ValueError, match="split"):
        pool_files(root, "test")


@pytest.mark.parametrize(
    "a, b",
    [
        ("d/left01.jpg", "d/right14.jpg"),
        ("d/aloeL.jpg", "d/aloeR.jpg"),
        ("d/graf1.png", "d/graf3.png"),
        ("w/Path/contents/images/1920x1080.jpg", "w/Path/contents/images/2560x1600.jpg"),
    ],
)
def test_group_key_joins_frames_of_one_scene(a, b):
    assert group_key("p", a) == group_key("p", b)
    assert group_key("p", a) != group_key("p", "d/apple.jpg")


def test_photo_verdict_on_photos_and_drawings():
    from kpn_core.photos import skimage_data_dir

    for name in ("astronaut.png", "coffee.png", "camera.png"):
        assert photo_verdict(cv2.cvtColor(cv2.imread(str(skimage_data_dir() / name)), cv2.COLOR_BGR2RGB)) is None
    assert photo_verdict(_figure()) is not None
    assert photo_verdict(np.full((400, 400, 3), 128, np.uint8)) is not None  # flat
    ramp = np.tile(np.linspace(0, 255, 400).astype(np.uint8)[None, :, None], (400, 1, 3))
    assert photo_verdict(ramp) is not None  # a gradient: no texture


def test_dep5_licence_lookup(tmp_path):
    c = tmp_path / "copyright"
    c.write_text(
        "Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/\n\n"
        "Files: *\nCopyright: 2020 Someone\nLicense: GPL-2+\n\n"
        "Files: 16.04/bridge_by_A.jpg\n       16.04/tree_by_B.jpg\nCopyright: A, 2018\nLicense: CC-BY-4.0\n\n"
        "Files: 16.04/sea.jpg\nCopyright: C\nLicense: CC0-1.0\n comment line\n"
    )
    stanzas = dep5_licences(c)
    assert file_licence(stanzas, "usr/share/backgrounds/tree_by_B.jpg") == ("CC-BY-4.0", "A, 2018")
    assert file_licence(stanzas, "usr/share/backgrounds/sea.jpg") == ("CC0-1.0", "C")
    assert file_licence(stanzas, "usr/share/backgrounds/other.jpg") is None  # the package licence applies


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_fetch_from_a_deb_file(tmp_path, pool):
    """The whole fetch path on a real (small, locally built) .deb: unpack, per-file licence, pool."""
    _, _, photos = pool
    pkg = tmp_path / "pkg"
    coll = pkg / "usr/share/palapeli/collection"
    coll.mkdir(parents=True)
    shutil.copy(photos[2].path, coll / "coffee.jpg")  # PNG bytes: OpenCV reads by content
    shutil.copy(photos[2].path.with_name("astronaut.png"), coll / "astro.jpg")
    (coll / "astro.desktop").write_text(
        "[Desktop Entry]\nName=A\nName[de]=B\nX-KDE-PluginInfo-Author=NASA\nX-KDE-PluginInfo-License=Public Domain\n"
    )
    (pkg / "usr/share/doc/palapeli-data").mkdir(parents=True)
    (pkg / "usr/share/doc/palapeli-data/copyright").write_text("Files: *\nCopyright: x\nLicense: GPL-2+\n")
    debs = tmp_path / "debs"
    build_deb(debs, "palapeli-data", {str(f.relative_to(pkg)): f.read_bytes() for f in pkg.rglob("*") if f.is_file()})
    source = next(s for s in DEBIAN_SOURCES if s.package == "palapeli-data")
    m = fetch(tmp_path / "bg", sources=[source], debs=debs, builtin=False)
    lic = {f["path"].split("/")[-1]: (f["licence"], f["author"]) for f in m["files"]}
    assert lic == {"astro.jpg": ("Public Domain", "NASA"), "coffee.jpg": (source.licence, "")}
    assert m["packages"] == ["palapeli-data"]


def test_cli_names_a_bad_package(tmp_path, capsys):
    assert kpn(["backgrounds", "fetch", "--out", str(tmp_path / "bg"), "--packages", "nosuch"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nosuch" in err[0]


def test_a_whole_pool_is_not_taken_as_backgrounds(pool):
    from kpn_core.photos import background_files

    root, manifest, _ = pool
    with pytest.raises(ValueError, match="heldout"):
        background_files(str(root))
    assert len(background_files(str(root / "train"))) == manifest["counts"]["train"]


def test_builtin_training_photos_leave_out_the_pools_held_out_ones(pool):
    from kpn_core.photos import background_files

    _, manifest, _ = pool
    held = {f["path"].split("/")[-1] for f in manifest["files"] if f["split"] == "heldout"}
    train = {p.name for p in background_files("builtin-train")}
    assert train and not train & held
    assert {p.name for p in background_files("builtin")} - train == held & {p.name for p in background_files("builtin")}
    heldout = {p.name for p in background_files("builtin-heldout")}  # the demo's backgrounds
    assert heldout and heldout == held & {p.name for p in background_files("builtin")} and not heldout & train
