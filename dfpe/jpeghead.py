"""The displayed size of a plain JPEG from its header, without Pillow.

Opening a JPEG with Pillow costs ~100 µs (its plugin machinery, every APP segment kept),
which is most of ``dfpe convert``'s time per file on a big folder. This reader walks the
markers up to the start of scan in one read and answers only for a file whose header it
understands completely: SOF0/1/2 with 8-bit samples and 1, 3 or 4 components, well-formed
DQT tables, at most one EXIF block whose first IFD is entirely in bounds, and no XMP or
MPO segment (Pillow reads an orientation or a frame list from those). For anything else it
returns None and the caller asks :func:`dfpe.imageio.image_size`, which is the reference:
on every file this reader answers for, both give the same (width, height) after EXIF
orientation (tests/test_jpeghead.py).
"""

from __future__ import annotations

import os
import stat

#: Bytes read at most: the whole header of a typical photo (EXIF thumbnails included).
HEAD_BYTES = 1 << 16
#: Bytes read first (most headers end well within them).
FIRST_BYTES = 1 << 13
_SOF = {0xC0, 0xC1, 0xC2}
#: Segments that carry nothing Pillow looks at for the size (APPn are checked below).
_SKIP = {0xC4, 0xDD, 0xFE, *range(0xE0, 0xF0)}
_SWAPPING = {5, 6, 7, 8}
#: TIFF field types 1..12 and their unit sizes (what Pillow loads without complaint).
_TIFF_UNIT = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_XMP = b"http://ns.adobe.com/xap/1.0/\x00"
#: :data:`dfpe.imageio.MAX_PIXELS` (not imported: that would load Pillow; a test pins them equal).
MAX_PIXELS = 120_000_000


def _orientation(tiff: bytes) -> int | None:
    """EXIF orientation from IFD0 of a TIFF block (1 when absent); None when in doubt."""
    if len(tiff) < 8:
        return None
    order = tiff[:4]
    if order == b"II*\x00":
        big = "little"
    elif order == b"MM\x00*":
        big = "big"
    else:
        return None
    off = int.from_bytes(tiff[4:8], big)
    if off < 8 or off + 2 > len(tiff):
        return None
    n = int.from_bytes(tiff[off:off + 2], big)
    end = off + 2 + 12 * n
    if end + 4 > len(tiff):  # the entries and the next-IFD pointer
        return None
    found: int | None = None
    for e in range(off + 2, end, 12):
        tag = int.from_bytes(tiff[e:e + 2], big)
        typ = int.from_bytes(tiff[e + 2:e + 4], big)
        count = int.from_bytes(tiff[e + 4:e + 8], big)
        unit = _TIFF_UNIT.get(typ)
        if unit is None or count == 0:
            return None
        size = unit * count
        if size > 4 and int.from_bytes(tiff[e + 8:e + 12], big) + size > len(tiff):
            return None
        if tag == 0x0112:
            if found is not None or typ != 3 or count != 1:
                return None
            found = int.from_bytes(tiff[e + 8:e + 10], big)
    return 1 if found is None else found


def _parse(head: bytes) -> tuple[int, int] | None:
    if head[:3] != b"\xff\xd8\xff":
        return None
    i, n = 2, len(head)
    size: tuple[int, int] | None = None
    exif: bytes | None = None
    while i + 4 <= n:
        if head[i] != 0xFF:
            return None
        marker = head[i + 1]
        if marker == 0xDA:  # start of scan: the header is complete
            if size is None:
                return None
            w, h = size
            orient = 1 if exif is None else _orientation(exif)
            if orient is None:
                return None
            return (h, w) if orient in _SWAPPING else (w, h)
        length = (head[i + 2] << 8) | head[i + 3]
        if length < 2 or i + 2 + length > n:
            return None
        seg = head[i + 4:i + 2 + length]
        if marker in _SOF:
            if size is not None or len(seg) < 6 or seg[0] != 8 or seg[5] not in (1, 3, 4):
                return None
            h, w = (seg[1] << 8) | seg[2], (seg[3] << 8) | seg[4]
            if w == 0 or h == 0 or w * h > MAX_PIXELS:
                return None
            size = (w, h)
        elif marker == 0xDB:
            s = seg
            while s:
                qt = 1 + (64 if s[0] < 16 else 128)
                if len(s) < qt:
                    return None
                s = s[qt:]
        elif marker == 0xE1:
            if seg.startswith(b"Exif\x00\x00"):
                if exif is not None:
                    return None
                exif = seg[6:]
            elif seg.startswith(_XMP):
                return None
        elif marker == 0xE2 and (seg.startswith(b"MPF\x00") or (seg.startswith(b"ICC_PROFILE\x00") and len(seg) < 14)):
            return None
        elif marker == 0xED or (marker in (0xE0, 0xEE) and seg.startswith((b"JFIF", b"Adobe")) and len(seg) < 12):
            return None  # Photoshop blocks, short JFIF/Adobe blocks: Pillow's own parsing decides
        elif marker not in _SKIP:
            return None
        i += 2 + length
    return None


def read_size(path: str, follow_symlinks: bool = True) -> tuple[bool, tuple[int, int] | None]:
    """(whether ``path`` is a regular file, its :func:`jpeg_size` or None). Not a regular
    file: one that cannot be opened, a FIFO (it does not block), or, with
    ``follow_symlinks`` False, a symlink."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    if not follow_symlinks:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return False, None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False, None
        # The first few KiB hold a plain header; reading 64 KiB of every photo costs twice
        # as much. A header that runs past them (an EXIF thumbnail) is read on to HEAD_BYTES.
        head = os.read(fd, FIRST_BYTES)
        size = _parse(head)
        if size is None and len(head) == FIRST_BYTES:
            head += os.read(fd, HEAD_BYTES - FIRST_BYTES)
            size = _parse(head)
        return True, size
    except OSError:
        return False, None
    finally:
        os.close(fd)


def jpeg_size(path: str) -> tuple[int, int] | None:
    """(width, height) after EXIF orientation of the regular JPEG file at ``path``, or None
    when this reader cannot vouch for it (not a plain JPEG, odd header, not a regular file):
    then ask :func:`dfpe.imageio.image_size`."""
    return read_size(path)[1]
