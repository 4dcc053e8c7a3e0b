"""Where the background photographs come from: Debian packages and scikit-image, with their licences.

:data:`DEBIAN_SOURCES` names the packages that ship real photographs under free licences
and where in each they are (:class:`Source`); :func:`download_package` unpacks one
(``apt-get download`` or a folder of .deb files, nothing installed), and
:func:`package_candidates` / :func:`skimage_candidates` list its image files as
:class:`Candidate` s, each with the licence and author its copyright file, DEP-5 stanza,
KDE metadata or .desktop file gives. kpn_core.backgrounds builds the pool from them.
"""

from __future__ import annotations

import fnmatch
import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from .photos import IMAGE_SUFFIXES, skimage_data_dir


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


APT_TIMEOUT_S = 600  # one package; a network that drops packets would otherwise stall a command for long


def fetch_deb(package: str, into: Path, debs: Path | None = None) -> Path:
    """The .deb file of ``package``: the last by name in ``debs`` (a folder of .deb files), else
    ``apt-get download`` into ``into`` (at most ``APT_TIMEOUT_S``). Raises FileNotFoundError naming
    the package when it cannot be had."""
    if debs is not None:
        found = sorted(Path(debs).glob(f"{package}_*.deb"))
        if found:
            return found[-1]
    if shutil.which("apt-get") is None:
        where = f"no .deb in {debs} and " if debs is not None else ""
        raise FileNotFoundError(f"{package}: {where}no apt-get on this machine")
    into.mkdir(parents=True, exist_ok=True)
    try:
        res = subprocess.run(
            ["apt-get", "download", package], cwd=into, capture_output=True, text=True, timeout=APT_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        raise FileNotFoundError(f"{package}: apt-get download took over {APT_TIMEOUT_S} s (no network?)") from None
    found = sorted(into.glob(f"{package}_*.deb"))
    if res.returncode != 0 or not found:
        msg = (res.stderr.strip().splitlines() or ["not found"])[-1]
        raise FileNotFoundError(f"{package}: apt-get download failed ({msg}); run 'apt-get update' first?")
    return found[-1]


def download_package(package: str, into: Path, debs: Path | None = None) -> Path:
    """Unpack a Debian package into ``into/<package>``: from ``debs`` (a folder of .deb files) or ``apt-get download``.

    Nothing is installed system-wide. Raises FileNotFoundError naming the package when
    it cannot be had.
    """
    target = into / package
    target.mkdir(parents=True, exist_ok=True)
    deb = fetch_deb(package, into, debs)
    subprocess.run(["dpkg-deb", "-x", str(deb), str(target)], check=True, capture_output=True)
    return target


__all__ = [
    "DEBIAN_SOURCES",
    "Candidate",
    "Source",
    "download_package",
    "fetch_deb",
    "package_candidates",
    "skimage_candidates",
]
