"""A pool of real background photographs, fetched from packages, with a fixed held-out part.

``kpn backgrounds fetch --out DIR`` (or :func:`fetch`) collects the real photographs
that Debian packages ship under free licences (plus scikit-image's bundled photos;
kpn_core.photo_sources lists them, with their licences, and downloads them),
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

import hashlib
import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from .files import OutputLock, rename_noreplace, umask_mode
from .photo_sources import DEBIAN_SOURCES, Candidate, Source, download_package, package_candidates, skimage_candidates

logger = logging.getLogger(__name__)

HELDOUT_FRACTION = 0.2
MAX_SIDE = 512  # short side of the stored photos (training crops need at most 3 x 128 px)
MIN_SIDE = 200  # smaller images are icons, thumbnails and figures
NEAR_DUPLICATE_BITS = 3  # average hashes this close: the same picture (another size, a re-encode)
MAX_PER_GROUP = 4  # a sequence of 30 near-identical frames must not dominate the pool
DEFAULT_CACHE = Path("~/.cache/kpn/backgrounds")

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
    "HELDOUT_FRACTION",
    "build_pool",
    "fetch",
    "group_key",
    "is_heldout",
    "photo_verdict",
    "pool_files",
]
