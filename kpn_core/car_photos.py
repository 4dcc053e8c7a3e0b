"""Real photographs of cars, for evaluation and the demo (never for training).

Few packages ship photographs of cars (docs/rendering.md, "Real car photographs found"): three
in Debian's ``opencv-doc``, a pickup behind YOLO's dog in ``darknet``, and a vintage tourer and
a pickup in the GIMP manual (``gimp-help-en``). :data:`CAR_PHOTOS` names each file, its licence
and a tight box ``(x0, y0, w, h)`` around the car in the photo's pixels (read off the photo by
eye, as a detector's box would be). :func:`framed_crop` squares that box with the margin of the
crop policy (docs/usage.md): the renders show a car's long side at a median 77% of the crop, so
the square is 1.3 times the box's long side. A tight square (margin 0) shows the car larger than
training ever did.

:func:`fetch_car_photos` copies the photos out of their packages (``apt-get download`` or a
folder of .deb files; nothing is installed, only the photos are kept) with a ``manifest.json``
of boxes and licences; a folder that already holds them all is reused as it is.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import tarfile
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .crops import Crop, square_box_around
from .files import write_bytes, write_json
from .photo_sources import fetch_deb

DEFAULT_CACHE = Path("~/.cache/kpn/car-photos")
FRAMING_MARGIN = 0.3  # 1 / 0.77: the renders' median framing of a car (docs/usage.md, crop policy)
MANIFEST = "manifest.json"

log = logging.getLogger(__name__)

LICENCES = {
    "opencv-doc": "Apache-2.0 AND BSD-3-Clause (opencv-doc's copyright file)",
    "darknet": "GPL-3.0+ or MIT or WTFPL (darknet's copyright file: Joseph Redmon)",
    "gimp-help-en": "GFDL-1.2+, no invariant sections (gimp-help-common's copyright file: the GIMP Documentation Team)",
}


@dataclass(frozen=True)
class CarPhoto:
    """A photograph with a car in it: where it is, and a tight box (x0, y0, w, h) around the car."""

    package: str
    path: str  # inside the unpacked package
    box: tuple[int, int, int, int]
    what: str

    @property
    def name(self) -> str:
        """The file name it is copied to: ``<package>--<file name>``."""
        return f"{self.package}--{Path(self.path).name}"


CAR_PHOTOS: tuple[CarPhoto, ...] = (
    CarPhoto("opencv-doc", "usr/share/doc/opencv-doc/examples/data/licenseplate_motion.jpg", (0, 20, 600, 420),
             "a silver saloon's rear, motion-blurred, wider than the frame"),
    CarPhoto("opencv-doc", "usr/share/doc/opencv-doc/examples/text/scenetext01.jpg", (400, 420, 300, 162),
             "a silver estate car side-on, its front behind a sign post"),
    CarPhoto("opencv-doc", "usr/share/doc/opencv-doc/examples/text/scenetext06.jpg", (85, 390, 135, 90),
             "a small red hatchback from the front three-quarter, cut by the frame's bottom"),
    CarPhoto("opencv-doc", "usr/share/doc/opencv-doc/opencv4/html/motion_original.jpg", (250, 118, 260, 182),
             "a white hatchback from the rear three-quarter, grey-scale, motion-blurred, red boxes drawn on it"),
    CarPhoto("darknet", "usr/share/darknet/data/dog.jpg", (465, 72, 235, 100),
             "a white pickup side-on across the street, behind YOLO's dog and bicycle"),
    CarPhoto("gimp-help-en", "usr/share/gimp/2.0/help/en/images/tutorials/quickie-jpeg-100.jpg", (10, 48, 288, 162),
             "a red 1930s open tourer from the front three-quarter"),
    CarPhoto("gimp-help-en",
             "usr/share/gimp/2.0/help/en/images/tutorials/tone-mapping/apple-orchard-truck-tone-mapped-with-Exposur.jpg",
             (28, 248, 612, 230), "a blue pickup side-on in an orchard"),
)  # fmt: skip


# scikit-image photographs without a car, none of them among the builtin backgrounds (kpn_core.photos,
# the calibration negatives of `kpn calibrate --negatives builtin`): held-out photos for the confidence.
NO_CAR_PHOTOS = (
    "brick", "camera", "clock", "coins", "grass", "gravel", "horse", "moon", "page", "text", "cell", "colorwheel",
    "logo",
)  # fmt: skip


def no_car_photo(name: str) -> np.ndarray:
    """A scikit-image photograph of :data:`NO_CAR_PHOTOS` as (H, W, 3) uint8 RGB (grey and binary ones replicated)."""
    from skimage import data

    img = getattr(data, name)()
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3]).astype(np.uint8)


def framed_crop(box, margin: float = FRAMING_MARGIN) -> Crop:
    """The square crop box ``(x0, y0, s, s)`` that frames a car's tight box as the renders frame theirs."""
    return square_box_around(box, margin)


def _extract(deb: Path, members: set[str]) -> dict[str, bytes]:
    """The bytes of ``members`` (paths inside the package) of a .deb, streamed: nothing else is unpacked."""
    proc = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    found: dict[str, bytes] = {}
    try:
        with tarfile.open(fileobj=proc.stdout, mode="r|*") as tar:
            for info in tar:
                name = info.name.removeprefix("./")
                if name in members and info.isfile():
                    found[name] = tar.extractfile(info).read()
                    if len(found) == len(members):
                        break
    except tarfile.TarError as err:
        raise FileNotFoundError(f"{deb.name}: not a readable Debian package ({err})") from None
    finally:
        proc.stdout.close()
        proc.kill()
        proc.wait()
    return found


def manifest_entry(photo: CarPhoto) -> dict:
    """What manifest.json says of a photo (lists, not tuples: as JSON reads back)."""
    crop, licence = list(framed_crop(photo.box)), LICENCES[photo.package]
    return {**asdict(photo), "box": list(photo.box), "file": photo.name, "crop": crop, "licence": licence}


def _is_car_photo_manifest(data) -> bool:
    """Whether parsed JSON is a manifest :func:`fetch_car_photos` wrote (a list of its entries)."""
    keys = {"package", "path", "box", "file"}
    return isinstance(data, list) and all(isinstance(e, dict) and keys <= set(e) for e in data)


def fetch_car_photos(
    out: str | os.PathLike = DEFAULT_CACHE, debs: str | os.PathLike | None = None, photos=CAR_PHOTOS
) -> list[dict]:
    """Copy ``photos`` out of their Debian packages into ``out``, with ``manifest.json``.

    Args:
        out: the folder (created); one that already holds every photo and its manifest is reused.
        debs: a folder of .deb files to take the packages from instead of ``apt-get download``.
    Returns:
        one manifest entry per photo: package, path, box, what, ``file`` (in ``out``), ``crop``
        (:func:`framed_crop`) and licence.
    Raises:
        FileNotFoundError: a package cannot be had (no apt-get, no network) or lacks a photo.
        FileExistsError: ``out`` holds a ``manifest.json`` of something else (left untouched).
    """
    out = Path(out).expanduser()
    entries = [manifest_entry(p) for p in photos]
    manifest = out / MANIFEST
    if manifest.is_file():
        try:
            held = json.loads(manifest.read_text())
        except ValueError:
            held = None  # not JSON: not ours either (ours is written atomically)
        if held == entries and all((out / e["file"]).is_file() for e in entries):
            return entries
        if not _is_car_photo_manifest(held):  # an older list of photos is ours, and refreshed
            raise FileExistsError(f"{manifest}: not a car-photo manifest; give another folder (nothing was written)")
    with tempfile.TemporaryDirectory(prefix="kpn-car-photos-") as tmp:
        for package in dict.fromkeys(p.package for p in photos):
            wanted = {p.path for p in photos if p.package == package}
            log.info("real car photos: %d from Debian's %s into %s (once)", len(wanted), package, out)
            deb = fetch_deb(package, Path(tmp), None if debs is None else Path(debs))
            found = _extract(deb, wanted)
            missing = sorted(wanted - set(found))
            if missing:
                raise FileNotFoundError(f"{package} ({deb.name}) has no {missing[0]}")
            for p in photos:
                if p.package == package:
                    write_bytes(out / p.name, found[p.path])
            if deb.parent == Path(tmp):
                deb.unlink()  # only the photos are kept
    write_json(manifest, entries)
    return entries


__all__ = [
    "CAR_PHOTOS", "NO_CAR_PHOTOS", "CarPhoto", "fetch_car_photos", "framed_crop", "manifest_entry", "no_car_photo",
]  # fmt: skip
