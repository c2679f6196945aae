"""Image reading that never trusts the file (DESIGN §3, §8).

Everything the library does with pixels goes through here, so that every part sees the
*displayed* image (EXIF orientation applied), always as 8-bit RGB, and so that a corrupt,
truncated, hostile or exotic file becomes one :class:`~dfpe.errors.ImageError` naming the
file and the reason instead of a crash, a hang or a half-decoded array.
"""

from __future__ import annotations

import hashlib
import io
import os
import stat
import warnings
from pathlib import Path
from typing import IO

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from dfpe.errors import ImageError

#: Largest image we decode (pixels). Orchard photos are ≤ 50 MP; anything bigger is far more
#: likely a decompression bomb (a tiny file that expands to gigabytes) than a photograph.
MAX_PIXELS = 120_000_000

#: EXIF orientations (tag 0x0112) that rotate by 90° and so swap width and height.
_SWAPPING_ORIENTATIONS = {5, 6, 7, 8}
_EXIF_ORIENTATION = 0x0112

#: Pillow modes converted straight to RGB (alpha is dropped, palettes are expanded).
_TO_RGB = {"1", "L", "P", "PA", "LA", "RGBA", "RGBa", "La", "CMYK", "YCbCr", "LAB", "HSV", "RGBX"}
_SIXTEEN_BIT = {"I;16", "I;16L", "I;16B", "I;16N", "I"}


def _open(source: str | Path | IO[bytes], name: str | Path) -> Image.Image:
    """Open lazily (header only) and refuse bombs before any pixel is decoded."""
    try:
        with warnings.catch_warnings():
            # Our own limit below decides; Pillow's warning threshold (89 MP) is lower.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(source)
    except FileNotFoundError:
        raise ImageError(name, "file not found") from None
    except IsADirectoryError:
        raise ImageError(name, "is a directory, not an image file") from None
    except PermissionError:
        raise ImageError(name, "permission denied") from None
    except UnidentifiedImageError:
        raise ImageError(name, "not an image, or an image format Pillow cannot read") from None
    except Image.DecompressionBombError as exc:
        raise ImageError(name, f"refused as a decompression bomb: {exc}") from None
    except Exception as exc:  # truncated or corrupt header: Pillow raises many kinds
        raise ImageError(name, f"corrupt image header ({type(exc).__name__}: {exc})") from None
    w, h = im.size
    if w <= 0 or h <= 0:
        im.close()
        raise ImageError(name, f"image has an empty size {w}x{h}")
    if w * h > MAX_PIXELS:
        im.close()
        raise ImageError(
            name, f"refused as a possible decompression bomb: {w}x{h} = {w * h:,} pixels > {MAX_PIXELS:,}"
        )
    return im


def _orientation(im: Image.Image) -> int:
    try:
        value = im.getexif().get(_EXIF_ORIENTATION, 1)
        return int(value) if isinstance(value, int) else 1
    except Exception:  # a broken EXIF block is not a broken image: show it as stored
        return 1


def _displayed_size(im: Image.Image) -> tuple[int, int]:
    w, h = im.size
    return (h, w) if _orientation(im) in _SWAPPING_ORIENTATIONS else (w, h)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of the displayed image (EXIF orientation applied), from the header only."""
    _check_regular(path)
    im = _open(path, path)
    try:
        return _displayed_size(im)
    finally:
        im.close()


def image_size_from_bytes(data: bytes, name: str | Path) -> tuple[int, int]:
    """Like :func:`image_size` for an in-memory file (e.g. LabelMe's embedded imageData)."""
    im = _open(io.BytesIO(data), name)
    try:
        return _displayed_size(im)
    finally:
        im.close()


def _to_rgb8(im: Image.Image, name: str | Path) -> np.ndarray:
    mode = im.mode
    if mode == "RGB":
        return np.array(im, dtype=np.uint8)
    if mode in _SIXTEEN_BIT:
        # 16-bit grey (and 32-bit integer grey, clipped to 16 bits) → 8 bits by /257, rounded:
        # 0 → 0 and 65535 → 255 exactly.
        a = np.asarray(im).astype(np.int64)
        a = np.clip(a, 0, 65535)
        g = ((a * 255 + 32767) // 65535).astype(np.uint8)
        return np.repeat(g[:, :, None], 3, axis=2)
    if mode in _TO_RGB:
        return np.array(im.convert("RGB"), dtype=np.uint8)
    raise ImageError(name, f"unsupported image mode {mode!r}")


def _decode(source: str | Path | IO[bytes], name: str | Path) -> np.ndarray:
    im = _open(source, name)
    try:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                im.load()  # the full decode: truncated or corrupt data fails here
                im = ImageOps.exif_transpose(im)
        except ImageError:
            raise
        except Image.DecompressionBombError as exc:
            raise ImageError(name, f"refused as a decompression bomb: {exc}") from None
        except Exception as exc:
            raise ImageError(name, f"corrupt or truncated image data ({type(exc).__name__}: {exc})") from None
        rgb = _to_rgb8(im, name)
    finally:
        im.close()
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ImageError(name, f"decoded to an unexpected array shape {rgb.shape}")
    return np.ascontiguousarray(rgb)


def read_image(path: str | Path) -> np.ndarray:
    """The displayed image as an H×W×3 uint8 RGB array (EXIF applied, 16-bit/grey/alpha/palette normalised)."""
    return _decode(path, path)


def read_image_bytes(data: bytes, name: str | Path) -> np.ndarray:
    """Like :func:`read_image` for an in-memory file; ``name`` is used in error messages."""
    return _decode(io.BytesIO(data), name)


def _check_regular(path: str | Path) -> None:
    """Refuse what is not a regular file before opening it: a FIFO would block forever."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise ImageError(path, "file not found") from None
    except PermissionError:
        raise ImageError(path, "permission denied") from None
    except OSError as exc:
        raise ImageError(path, f"cannot stat: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise ImageError(path, "not a regular file (a folder, FIFO, socket or device)")


def inspect_image(path: str | Path) -> tuple[int, int, str]:
    """(width, height after EXIF orientation, SHA-256) of an image file, decoding it all once.

    Registration calls this: the header alone passes a truncated JPEG, which would then fail
    only when somebody opens it in the app. The bytes are read once, for hash and decode; a
    JPEG is decoded at 1/8 scale (libjpeg still reads every scan to the end, so truncation
    and corrupt data still fail, at a fraction of the cost).
    """
    _check_regular(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except PermissionError:
        raise ImageError(path, "permission denied") from None
    except OSError as exc:
        raise ImageError(path, f"cannot read: {exc.strerror or exc}") from None
    im = _open(io.BytesIO(data), path)
    try:
        size = _displayed_size(im)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                if im.format == "JPEG":
                    im.draft(im.mode, (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
                im.load()
        except Image.DecompressionBombError as exc:
            raise ImageError(path, f"refused as a decompression bomb: {exc}") from None
        except Exception as exc:
            raise ImageError(path, f"corrupt or truncated image data ({type(exc).__name__}: {exc})") from None
    finally:
        im.close()
    return size[0], size[1], hashlib.sha256(data).hexdigest()


def sha256_of(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, streamed in 1 MiB chunks (photos can be large)."""
    _check_regular(path)
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    except FileNotFoundError:
        raise ImageError(path, "file not found") from None
    except IsADirectoryError:
        raise ImageError(path, "is a directory, not a file") from None
    except PermissionError:
        raise ImageError(path, "permission denied") from None
    return h.hexdigest()
