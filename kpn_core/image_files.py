"""Image files checked before they are decoded: whole PNGs of the right size, no truncated JPEG.

:func:`png_header` reads a PNG's size from its header and checks that the file ends with
its IEND chunk (two small reads: every file of a dataset is checked at load);
:func:`check_image_file` refuses a file that must not reach a decoder at all (a pipe, a
device, a truncated JPEG, which libjpeg would decode half grey).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def png_header(path: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of a complete PNG file, read from its header; checks the file ends with IEND.

    A cheap check (two small reads) that every file of a dataset is a whole PNG of the
    right size, done at load so a bad file is found before training, not hours in.

    Raises:
        ValueError: not a regular file, not a PNG, or truncated (the reason names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: not a regular file")
    with p.open("rb") as f:
        head = f.read(24)
        if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
            raise ValueError(f"{p}: not a PNG file")
        w, h = struct.unpack(">II", head[16:24])
        f.seek(0, os.SEEK_END)
        if f.tell() < 24 + len(PNG_IEND):
            raise ValueError(f"{p}: truncated PNG file")
        f.seek(-len(PNG_IEND), os.SEEK_END)
        if f.read() != PNG_IEND:
            raise ValueError(f"{p}: truncated PNG file (no IEND chunk at its end)")
    if w == 0 or h == 0:
        raise ValueError(f"{p}: PNG of size {w}x{h}")
    return int(h), int(w)


JPEG_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".jfif")


def check_image_file(path: str | os.PathLike) -> Path:
    """Refuse what must not be decoded as an image: a missing or non-regular file (a FIFO
    would block ``imread`` forever, a device could be endless) or a truncated JPEG.

    libjpeg decodes a truncated JPEG to an image that is grey below the cut and only
    prints a warning; here a JPEG must end with its EOI marker (``FF D9``, trailing
    zero padding allowed), and one with other bytes after it (some cameras append
    data) is decoded by Pillow, which raises on a truncated file. A truncated PNG is
    refused by the decoder itself (``cv2.imread`` returns None).

    Returns:
        ``path`` as a Path.
    Raises:
        ValueError: naming the file and the problem.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror})") from None
    import stat as _stat

    if not _stat.S_ISREG(st.st_mode):
        raise ValueError(f"{p}: not a regular file (a pipe, device or folder is not read as an image)")
    try:
        with p.open("rb") as f:
            head = f.read(3)
            if head[:2] != b"\xff\xd8":
                return p
            f.seek(max(0, st.st_size - 4096))
            tail = f.read().rstrip(b"\x00")
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror})") from None
    if tail.endswith(b"\xff\xd9"):
        return p
    try:
        from PIL import Image, ImageFile

        ImageFile.LOAD_TRUNCATED_IMAGES = False
        with Image.open(p) as im:
            im.load()
    except Exception as e:  # OSError "image file is truncated", SyntaxError, ...
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{p}: truncated or corrupt JPEG ({why})") from None
    return p
