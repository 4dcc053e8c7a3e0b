"""A pool of real background photographs, fetched from packages, with a fixed held-out part.

``kpn backgrounds fetch --out DIR`` (or :func:`fetch`) collects the real photographs
that Debian packages ship under free licences (plus scikit-image's bundled photos),
drops documentation figures, diagrams and near-duplicates, shrinks each photo to at
most ``MAX_SIDE`` pixels on its short side and writes::

    DIR/train/<sha1>.jpg       photos for training (--backgrounds DIR/train)
    DIR/heldout/<sha1>.jpg     never used for training: evaluation sets only
    DIR/manifest.json          per file: split, source package, path in the package,
                               licence, author where the package names one, size
    DIR/contact-sheet.jpg      every kept photo, for a person to look at

The split is by a hash of each photo's *group* (package, folder and file name with
trailing digits and left/right markers removed), not of the file: the frames of one
sequence or the two images of a stereo pair land on the same side, so the held-out
part shares no scene with training. ``HELDOUT_FRACTION`` = 0.2 of the groups are
held out; the rule depends only on names, so it is the same on every machine and
for every later fetch. Nothing here is committed to git: the photos stay in the
cache folder (default ``~/.cache/kpn/backgrounds``).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .files import OutputLock, rename_noreplace, umask_mode
from .photos import IMAGE_SUFFIXES, skimage_data_dir

logger = logging.getLogger(__name__)

HELDOUT_FRACTION = 0.2
MAX_SIDE = 512  # short side of the stored photos (training crops need at most 3 x 128 px)
MIN_SIDE = 200  # smaller images are icons, thumbnails and figures
NEAR_DUPLICATE_BITS = 3  # average hashes this close: the same picture (another size, a re-encode)
MAX_PER_GROUP = 4  # a sequence of 30 near-identical frames must not dominate the pool
DEFAULT_CACHE = Path("~/.cache/kpn/backgrounds")


@dataclass(frozen=True)
class Source:
    """Where a package keeps photographs, and their licence as its copyright file gives it.

    ``patterns`` are globs relative to the unpacked package (``fnmatch``: ``*`` also
    crosses folders). ``licence`` is the package's licence for these files; where the
    package states a per-file licence (DEP-5 stanzas, palapeli's .desktop files), the
    manifest records that instead.
    """

    package: str
    patterns: tuple[str, ...]
    licence: str
    note: str = ""


# KDE's wallpapers that are photographs (looked at; the others are drawn), one size each.
PLASMA_PHOTOS = (
    "BytheWater",
    "ColdRipple",
    "ColorfulCups",
    "DarkestHour",
    "EveningGlow",
    "FallenLeaf",
    "Grey",
    "Kite",
    "OneStandsOut",
    "Path",
    "summer_1am",
)
PLASMA_SIZES = ("1920x1080.*", "2560x1600.*")  # the second only for ColorfulCups (the near-duplicate rule)

# Every entry: its copyright file was read (Debian 12 versions); all are in Debian main
# (DFSG-free: use, modification and redistribution allowed).
DEBIAN_SOURCES: tuple[Source, ...] = (
    Source(
        "palapeli-data",
        ("usr/share/palapeli/collection/*.jpg", "usr/share/palapeli/backgrounds/*.jpg"),
        "GFDL/CC-BY-SA (per photo, Wikimedia Commons; see the .desktop file)",
        "landscape, animal, building photographs",
    ),
    Source(
        "opencv-doc",
        ("usr/share/doc/opencv-doc/examples/data/*", "usr/share/doc/opencv-doc/examples/*/data/*"),
        "Apache-2.0 AND BSD-3-Clause",
        "OpenCV sample photos: scenes, fruit, building, stereo, chessboards",
    ),
    Source("libvlfeat-doc", ("usr/share/doc/libvlfeat-d*/doc/*",), "BSD-2-clause", "VLFeat demo photographs"),
    Source("mrpt-common", ("usr/share/mrpt/*",), "BSD-3-clause", "MRPT example camera images"),
    Source("lomiri-wallpapers-16.04", ("usr/share/backgrounds/*",), "CC-BY-4.0 / CC-BY-SA-4.0 / CC0-1.0 (per photo)"),
    Source("mate-backgrounds", ("usr/share/backgrounds/mate/nature/*",), "GPL-2+ / CC-BY-SA (per photo)"),
    Source(
        "plasma-workspace-wallpapers",
        tuple(f"usr/share/wallpapers/{n}/contents/images/{size}" for n in PLASMA_PHOTOS for size in PLASMA_SIZES),
        "LGPL-3 (per photo, metadata.json)",
        "the photographs among KDE's wallpapers (the rest are drawn)",
    ),
)
# Looked at and left out: insighttoolkit5-examples (medical scans); lomiri-wallpapers-20.04,
# ukui-wallpapers, gnome-backgrounds and sway-backgrounds (digital art: gradients, drawings);
# palapeli's backgrounds/ are low-contrast textures the filters reject anyway.

# Files that pass the filters but are not photographs of a scene, or show a car (the
# object itself must not be a background), by package and file name.
EXCLUDED: dict[str, frozenset[str]] = {
    "opencv-doc": frozenset(
        {
            "licenseplate_motion.jpg",  # a car: used as a real car photo instead (benchmarks/eval_sets.py)
            "WindowsLogo.jpg",
            "LinuxLogo.jpg",
            "gradient.png",
            "pic1.png",
            "pic2.png",
            "pic3.png",
            "pic4.png",
            "pic5.png",
            "pic6.png",
            "pca_test1.jpg",
            "starry_night.jpg",  # a painting
            "digits.png",  # handwritten digits on white
            "text_defocus.jpg",
            "text_motion.jpg",
            "imageTextN.png",
            "imageTextR.png",
        }
    ),
    "libvlfeat-doc": frozenset({"placeholder.jpg", "caltech-collage.jpg"}),  # a painting; a collage with borders
    "lomiri-wallpapers-16.04": frozenset({"umang_by_Abhishek_Mudgal.jpg"}),  # a colour gradient
}

# scikit-image's bundled photographs (installed with the package) and their licences,
# from the docstrings of skimage.data.
SKIMAGE_PHOTOS: dict[str, str] = {
    "astronaut.png": "public domain (NASA)",
    "chelsea.png": "CC0 (Stefan van der Walt)",
    "coffee.png": "CC0 (Rachel Michetti)",
    "hubble_deep_field.jpg": "public domain (NASA/ESA, HubbleSite)",
    "ihc.png": "no copyright restrictions (skimage.data.immunohistochemistry)",
    "motorcycle_left.png": "Middlebury stereo 2014, distributed with scikit-image (BSD-3-Clause)",
    "motorcycle_right.png": "Middlebury stereo 2014, distributed with scikit-image (BSD-3-Clause)",
    "retina.jpg": "Wikimedia Commons (skimage.data.retina)",
    "rocket.jpg": "public domain (SpaceX)",
    "camera.png": "CC0 (Lav Varshney)",
    "brick.png": "CC0 (CC0Textures)",
    "gravel.png": "CC0 (CC0Textures)",
    "grass.png": "skimage.data.grass (DeviantArt, free use)",
    "coins.png": "no known copyright restrictions (Brooklyn Museum)",
}


@dataclass
class Candidate:
    """One image file offered to the pool."""

    path: Path  # where it is on disk now
    package: str  # source package ("scikit-image" for the bundled photos)
    relpath: str  # path inside the package (names the group and the manifest entry)
    licence: str
    author: str = ""


# ----------------------------------------------------------------------------- rules


def group_key(package: str, relpath: str) -> str:
    """The scene a file belongs to: package, folder, file stem without trailing digits/left/right markers.

    ``opencv-doc:.../data/left`` for ``left01.jpg`` .. ``right14.jpg``; ``aloe`` for
    ``aloeL.jpg``/``aloeR.jpg``; ``graf`` for ``graf1.png``/``graf3.png``.
    """
    p = Path(relpath)
    stem = p.stem
    if re.fullmatch(r"\d+x\d+", stem):  # one picture in several sizes (KDE wallpapers): the folder is the group
        stem = "any-size"
    if re.fullmatch(r".*[a-z][A-Z]", stem):  # aloeL / aloeR, leuvenA / leuvenB
        stem = stem[:-1]
    stem = re.sub(r"[_\-. ]*\d+$", "", stem.lower())
    stem = re.sub(r"[_\-. ]+(left|right|l|r)$", "", stem)
    stem = re.sub(r"^(left|right)$", "stereo", stem)
    stem = re.sub(r"[_\-. ]*\d+$", "", stem) or "image"  # 0_left .. 3_right: one stereo sequence
    return f"{package}:{p.parent.as_posix()}/{stem}"


def is_heldout(key: str, fraction: float = HELDOUT_FRACTION) -> bool:
    """Whether a group is held out: the first 32 bits of its SHA-1, as a fraction, below ``fraction``."""
    return int(hashlib.sha1(key.encode()).hexdigest()[:8], 16) / 2**32 < fraction


def photo_stats(rgb: np.ndarray) -> dict[str, float]:
    """Statistics that tell photographs from figures, of an (H, W, 3) uint8 RGB image.

    Measured on the image shrunk to 256 px on its long side: ``flat`` (fraction of
    pixels whose 4-neighbour differences are all zero: drawn areas), ``top_colour``
    (fraction taken by the most common colour, quantised to 5 bits per channel),
    ``white`` (fraction near white), ``colours`` (distinct quantised colours / pixels; grey
    images are quantised to their 256 levels instead),
    ``grey`` (whether the channels are nearly equal), ``std`` (grey-level spread, of 255),
    ``texture`` (fraction of pixels whose grey Laplacian exceeds 6 levels: 0 for gradients).
    """
    h, w = rgb.shape[:2]
    s = 256 / max(h, w)
    small = (
        cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else rgb
    )
    img = small.astype(np.int16)
    dx = np.abs(np.diff(img, axis=1)).max(axis=2)[:-1, :]
    dy = np.abs(np.diff(img, axis=0)).max(axis=2)[:, :-1]
    flat = float(((dx == 0) & (dy == 0)).mean())
    chroma = float(np.abs(img - img.mean(axis=2, keepdims=True)).mean())
    grey = chroma < 2.0
    if grey:  # 256 grey levels, as many bins as a colour image has colours at 5 bits would be unfair
        codes = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.int32)
    else:
        q = (small >> 3).astype(np.int32)
        codes = (q[..., 0] << 10) | (q[..., 1] << 5) | q[..., 2]
    counts = np.bincount(codes.ravel(), minlength=1 << 15)
    lap = cv2.Laplacian(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32), cv2.CV_32F, ksize=1)
    return {
        "flat": flat,
        "texture": float((np.abs(lap) > 6).mean()),
        "top_colour": float(counts.max() / codes.size),
        "white": float((small.min(axis=2) > 240).mean()),
        "colours": float((counts > 0).sum() / codes.size),
        "grey": grey,
        "std": float(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).std()),
    }


def photo_verdict(rgb: np.ndarray) -> str | None:
    """None when the image looks like a photograph, else why not (one phrase)."""
    h, w = rgb.shape[:2]
    if min(h, w) < MIN_SIDE:
        return f"small ({w}x{h})"
    if max(h, w) > 6 * min(h, w):
        return f"strip ({w}x{h})"
    st = photo_stats(rgb)
    if st["flat"] > 0.25:
        return f"flat areas ({st['flat']:.0%} of pixels)"
    if st["top_colour"] > 0.25:
        return f"one colour covers {st['top_colour']:.0%}"
    if st["white"] > 0.3:
        return f"white page ({st['white']:.0%})"
    if st["texture"] < 0.005:
        return f"no texture ({st['texture']:.1%} of pixels)"
    if st["std"] < 12:
        return f"nearly uniform (grey std {st['std']:.1f})"
    if not st["grey"] and st["colours"] < 0.003:
        return f"few colours ({st['colours']:.3f} per pixel)"
    return None


def average_hash(rgb: np.ndarray) -> int:
    """64-bit average hash of the image's 8x8 grey thumbnail (near-duplicates share it or differ in few bits)."""
    g = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (8, 8), interpolation=cv2.INTER_AREA)
    bits = (g > g.mean()).ravel()
    return int("".join("1" if b else "0" for b in bits), 2)


# ----------------------------------------------------------------------------- licences


def dep5_licences(copyright_file: Path) -> list[tuple[list[str], str, str]]:
    """(patterns, licence, copyright) of each ``Files:`` stanza of a DEP-5 copyright file, in order."""
    stanzas, cur = [], {}
    key = None
    for line in copyright_file.read_text(errors="replace").splitlines() + [""]:
        if not line.strip():
            if "files" in cur:
                stanzas.append(
                    (cur["files"].split(), cur.get("license", "").split("\n")[0].strip(), cur.get("copyright", ""))
                )
            cur, key = {}, None
        elif line[0] in " \t" and key:
            cur[key] += "\n" + line.strip()
        elif ":" in line:
            key, value = line.split(":", 1)
            key = key.strip().lower()
            cur[key] = value.strip()
    return stanzas


def file_licence(stanzas: list[tuple[list[str], str, str]], relpath: str) -> tuple[str, str] | None:
    """(licence, copyright) of the last DEP-5 stanza whose pattern matches the file's name, or None.

    Installed paths differ from upstream ones, so a pattern with a folder matches by
    its file-name part; ``*`` stanzas are skipped (the package licence covers them).
    """
    name = Path(relpath).name
    hit = None
    for patterns, licence, copyright_ in stanzas:
        for pat in patterns:
            if (
                pat != "*"
                and "debian/" not in pat
                and fnmatch.fnmatch(name, Path(pat).name)
                and "*" not in Path(pat).name
            ):
                hit = (licence, " ".join(copyright_.split()))
    return hit


def kde_licence(image: Path) -> tuple[str, str] | None:
    """(licence, author) from a KDE wallpaper's ``metadata.json`` (``NAME/contents/images/FILE``), or None."""
    meta = image.parent.parent.parent / "metadata.json"
    if not meta.is_file():
        return None
    try:
        plugin = json.loads(meta.read_text()).get("KPlugin", {})
    except (json.JSONDecodeError, AttributeError):
        return None
    licence = plugin.get("License")
    authors = ", ".join(a.get("Name", "") for a in plugin.get("Authors", []) if isinstance(a, dict))
    return (licence, authors) if licence else None


def desktop_licence(image: Path) -> tuple[str, str] | None:
    """(licence, author) from a palapeli-style ``.desktop`` file beside ``image``, or None."""
    desktop = image.with_suffix(".desktop")
    if not desktop.is_file():
        return None
    fields = dict(
        line.split("=", 1)
        for line in desktop.read_text(errors="replace").splitlines()
        if "=" in line and "[" not in line.split("=")[0]
    )
    licence = fields.get("X-KDE-PluginInfo-License", "").strip()
    author = fields.get("X-KDE-PluginInfo-Author", "").strip()
    site = fields.get("X-KDE-PluginInfo-Website", "").strip()
    if not licence:
        return None
    return licence, f"{author} ({site})" if site else author


# ----------------------------------------------------------------------------- candidates


def skimage_candidates() -> list[Candidate]:
    """scikit-image's bundled photographs (installed, no download)."""
    root = skimage_data_dir()
    return [
        Candidate(root / name, "scikit-image", f"skimage/data/{name}", licence)
        for name, licence in SKIMAGE_PHOTOS.items()
        if (root / name).is_file()
    ]


def package_candidates(root: Path, source: Source) -> list[Candidate]:
    """Image files of an unpacked package (``root`` holds its ``usr/``), with per-file licences."""
    copyright_file = root / "usr/share/doc" / source.package / "copyright"
    stanzas = dep5_licences(copyright_file) if copyright_file.is_file() else []
    out = []
    for path in sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES + (".ppm", ".pgm")
    ):
        rel = path.relative_to(root).as_posix()
        if not any(fnmatch.fnmatch(rel, pat) for pat in source.patterns):
            continue
        if path.name in EXCLUDED.get(source.package, ()):
            continue
        licence, author = source.licence, ""
        found = desktop_licence(path) or kde_licence(path) or file_licence(stanzas, rel)
        if found:
            licence, author = found
        out.append(Candidate(path, source.package, rel, licence, author))
    return out


def download_package(package: str, into: Path, debs: Path | None = None) -> Path:
    """Unpack a Debian package into ``into/<package>``: from ``debs`` (a folder of .deb files) or ``apt-get download``.

    Nothing is installed system-wide. Raises FileNotFoundError naming the package when
    it cannot be had.
    """
    target = into / package
    target.mkdir(parents=True, exist_ok=True)
    deb = None
    if debs is not None:
        found = sorted(Path(debs).glob(f"{package}_*.deb"))
        deb = found[-1] if found else None
    if deb is None:
        if shutil.which("apt-get") is None:
            raise FileNotFoundError(f"{package}: no .deb in --debs and no apt-get on this machine")
        res = subprocess.run(["apt-get", "download", package], cwd=into, capture_output=True, text=True)
        found = sorted(into.glob(f"{package}_*.deb"))
        if res.returncode != 0 or not found:
            msg = (res.stderr.strip().splitlines() or ["not found"])[-1]
            raise FileNotFoundError(f"{package}: apt-get download failed ({msg}); run 'apt-get update' first?")
        deb = found[-1]
    subprocess.run(["dpkg-deb", "-x", str(deb), str(target)], check=True, capture_output=True)
    return target


# ----------------------------------------------------------------------------- the pool


def build_pool(out: str | os.PathLike, candidates: Iterable[Candidate], overwrite: bool = False) -> dict:
    """Filter, de-duplicate, shrink and split ``candidates`` into a pool at ``out`` (layout: module docstring).

    Written into a hidden sibling folder and renamed when complete; ``out`` must not
    exist unless ``overwrite`` (then it is replaced only once the new pool is whole).
    Returns the manifest (also ``out/manifest.json``).
    """
    out = Path(out).expanduser()
    _check_replaceable(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(out, "background pool")  # one writer at a time
    tmp = None
    try:
        _check_replaceable(out, overwrite)
        tmp = Path(tempfile.mkdtemp(prefix=f".kpn-tmp-{out.name}-", dir=out.parent))
        manifest = _fill_pool(tmp, candidates)
        os.chmod(tmp, umask_mode(0o777))
        _check_replaceable(out, overwrite)  # something may have appeared there meanwhile
        if out.exists():
            old = out.with_name(f".kpn-old-{out.name}-{os.getpid()}")
            out.rename(old)
            rename_noreplace(tmp, out)
            shutil.rmtree(old)
        else:
            rename_noreplace(tmp, out)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        lock.release()
    return manifest


def _is_pool(path: Path) -> bool:
    try:
        return json.loads((path / "manifest.json").read_text()).get("format") == "kpn-backgrounds"
    except (OSError, ValueError, AttributeError):
        return False


def _check_replaceable(out: Path, overwrite: bool) -> None:
    """``--force`` replaces a pool (or an empty folder), never a folder of anything else."""
    if not os.path.lexists(out):
        return
    if not overwrite:
        raise FileExistsError(f"{out} already exists (pass --force to replace it)")
    if out.is_symlink() or not out.is_dir() or not (_is_pool(out) or not any(out.iterdir())):
        raise FileExistsError(
            f"{out} exists and is not a background pool (no kpn manifest.json); refusing to replace it "
            f"even with --force: remove it yourself or choose another path"
        )


def _fill_pool(root: Path, candidates: Iterable[Candidate]) -> dict:
    for split in ("train", "heldout"):
        (root / split).mkdir()
    files, rejected, seen_sha, seen_hash, per_group = [], [], set(), {}, {}
    thumbs = []
    for c in candidates:
        bgr = cv2.imread(str(c.path), cv2.IMREAD_COLOR)
        if bgr is None:
            rejected.append({"package": c.package, "path": c.relpath, "why": "unreadable"})
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        why = photo_verdict(rgb)
        sha = hashlib.sha1(c.path.read_bytes()).hexdigest()
        key = group_key(c.package, c.relpath)
        ah = average_hash(rgb)
        if why is None and sha in seen_sha:
            why = "same file as another"
        twin = next((rel for h, rel in seen_hash.items() if bin(h ^ ah).count("1") <= NEAR_DUPLICATE_BITS), None)
        if why is None and twin is not None:
            why = f"near-duplicate of {twin}"
        if why is None and per_group.get(key, 0) >= MAX_PER_GROUP:
            why = f"group {key} already has {MAX_PER_GROUP}"
        if why is not None:
            rejected.append({"package": c.package, "path": c.relpath, "why": why})
            continue
        seen_sha.add(sha)
        seen_hash[ah] = c.relpath
        per_group[key] = per_group.get(key, 0) + 1
        split = "heldout" if is_heldout(key) else "train"
        h, w = rgb.shape[:2]
        s = MAX_SIDE / min(h, w)
        if s < 1:
            bgr = cv2.resize(bgr, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        name = f"{split}/{sha[:16]}.jpg"
        if not cv2.imwrite(str(root / name), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92]):
            raise OSError(f"could not write {root / name}")
        files.append(
            {
                "file": name,
                "split": split,
                "group": key,
                "package": c.package,
                "path": c.relpath,
                "licence": c.licence,
                "author": c.author,
                "sha1": sha,
                "original_size": [w, h],
                "stored_size": [bgr.shape[1], bgr.shape[0]],
            }
        )
        thumbs.append(
            cv2.resize(bgr[: min(bgr.shape[:2]), : min(bgr.shape[:2])], (96, 96), interpolation=cv2.INTER_AREA)
        )
    if not files:
        raise ValueError("no photographs passed the filters (nothing to build a pool from)")
    manifest = {
        "format": "kpn-backgrounds",
        "version": 1,
        "heldout_fraction": HELDOUT_FRACTION,
        "split_rule": "SHA-1 of the group key; first 32 bits / 2**32 < heldout_fraction: heldout",
        "max_side": MAX_SIDE,
        "counts": {s: sum(f["split"] == s for f in files) for s in ("train", "heldout")},
        "packages": sorted({f["package"] for f in files}),
        "files": files,
        "rejected": rejected,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    from .viz import contact_sheet

    sheet = contact_sheet([t[..., ::-1] for t in thumbs], columns=16)
    cv2.imwrite(str(root / "contact-sheet.jpg"), sheet[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    return manifest


def fetch(
    out: str | os.PathLike = DEFAULT_CACHE,
    sources: Iterable[Source] = DEBIAN_SOURCES,
    debs: str | os.PathLike | None = None,
    builtin: bool = True,
    overwrite: bool = False,
    keep_going: bool = True,
) -> dict:
    """Download the packages of ``sources`` (or take them from ``debs``), and build the pool at ``out``.

    A package that cannot be had is skipped with a warning when ``keep_going`` (the pool
    records which packages it holds), else raises.
    """
    out = Path(out).expanduser()
    _check_replaceable(out, overwrite)
    with tempfile.TemporaryDirectory(prefix="kpn-debs-") as work:
        candidates = skimage_candidates() if builtin else []
        for source in sources:
            try:
                root = download_package(source.package, Path(work), Path(debs).expanduser() if debs else None)
            except (FileNotFoundError, subprocess.CalledProcessError) as e:
                if not keep_going:
                    raise
                logger.warning("skipping %s: %s", source.package, e)
                continue
            found = package_candidates(root, source)
            logger.info("%s: %d image files", source.package, len(found))
            candidates += found
        return build_pool(out, candidates, overwrite=overwrite)


def pool_files(root: str | os.PathLike, split: str) -> list[Path]:
    """The photo files of one split (``train`` or ``heldout``) of a pool made by :func:`fetch`."""
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    root = Path(root).expanduser()
    if not (root / "manifest.json").is_file():
        raise FileNotFoundError(
            f"{root}: not a background pool (no manifest.json; make one with kpn backgrounds fetch)"
        )
    manifest = json.loads((root / "manifest.json").read_text())
    return [root / f["file"] for f in manifest["files"] if f["split"] == split]


__all__ = [
    "DEBIAN_SOURCES",
    "HELDOUT_FRACTION",
    "Candidate",
    "Source",
    "build_pool",
    "fetch",
    "group_key",
    "is_heldout",
    "photo_verdict",
    "pool_files",
]
