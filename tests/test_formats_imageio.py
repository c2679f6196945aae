"""dfpe.imageio on real files: EXIF, bit depths, modes, and every kind of bad image."""

from __future__ import annotations

import hashlib
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from dfpe.errors import ImageError
from dfpe.imageio import MAX_PIXELS, image_size, read_image, sha256_of


def _png_header_only(path: Path, width: int, height: int) -> Path:
    """A tiny PNG that claims to be width × height (a decompression bomb's header)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def test_plain_jpeg_and_png(tmp_path: Path) -> None:
    img = np.zeros((30, 40, 3), np.uint8)
    img[:, :, 2] = 200  # BGR red
    for name in ("a.jpg", "a.png"):
        cv2.imwrite(str(tmp_path / name), img)
        assert image_size(tmp_path / name) == (40, 30)
        rgb = read_image(tmp_path / name)
        assert rgb.shape == (30, 40, 3) and rgb.dtype == np.uint8
        assert rgb[..., 0].mean() > 190 and rgb[..., 2].mean() < 10  # RGB order, not BGR


@pytest.mark.parametrize("orientation,swapped", [(1, False), (3, False), (6, True), (8, True)])
def test_exif_orientation(tmp_path: Path, orientation: int, swapped: bool) -> None:
    stored = np.zeros((30, 40, 3), np.uint8)
    stored[:10, :10] = (255, 0, 0)  # a red marker at the stored top-left
    exif = Image.Exif()
    exif[0x0112] = orientation
    p = tmp_path / "rot.jpg"
    Image.fromarray(stored).save(p, exif=exif, quality=95)
    assert image_size(p) == ((30, 40) if swapped else (40, 30))
    rgb = read_image(p)
    assert rgb.shape == ((40, 30, 3) if swapped else (30, 40, 3))
    if orientation == 6:  # rotate 90° clockwise for display: stored top-left → displayed top-right
        assert rgb[2, -3, 0] > 200 and rgb[2, 2, 0] < 60


def test_sixteen_bit_grey_and_colour(tmp_path: Path) -> None:
    grey = (np.arange(30 * 40, dtype=np.uint32).reshape(30, 40) * 54).astype(np.uint16)
    grey[0, 0], grey[0, 1] = 0, 65535
    cv2.imwrite(str(tmp_path / "g16.png"), grey)
    rgb = read_image(tmp_path / "g16.png")
    assert rgb.dtype == np.uint8 and rgb.shape == (30, 40, 3)
    assert rgb[0, 0, 0] == 0 and rgb[0, 1, 0] == 255
    expect = ((grey.astype(np.int64) * 255 + 32767) // 65535).astype(np.uint8)
    assert np.array_equal(rgb[..., 0], expect) and np.array_equal(rgb[..., 1], rgb[..., 2])
    colour = np.full((30, 40, 3), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "c16.png"), colour)
    c = read_image(tmp_path / "c16.png")
    assert c.dtype == np.uint8 and c.shape == (30, 40, 3) and int(c.min()) == 255


@pytest.mark.parametrize("mode", ["L", "1", "P", "RGBA", "LA", "CMYK"])
def test_modes_become_rgb(tmp_path: Path, mode: str) -> None:
    im = Image.new("RGB", (40, 30), (10, 200, 30)).convert(mode)
    p = tmp_path / ("x.jpg" if mode == "CMYK" else "x.png")
    im.save(p)
    rgb = read_image(p)
    assert rgb.shape == (30, 40, 3) and rgb.dtype == np.uint8
    assert image_size(p) == (40, 30)


def test_unsupported_mode(tmp_path: Path) -> None:
    p = tmp_path / "float.tif"
    Image.fromarray(np.zeros((30, 40), np.float32), mode="F").save(p)
    with pytest.raises(ImageError, match=r"float\.tif: unsupported image mode 'F'"):
        read_image(p)


def test_missing_directory_and_non_image(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="nope.jpg: file not found"):
        image_size(tmp_path / "nope.jpg")
    with pytest.raises(ImageError, match="is a directory"):
        read_image(tmp_path)
    (tmp_path / "text.jpg").write_text("this is not an image\n")
    for fn in (image_size, read_image):
        with pytest.raises(ImageError, match=r"text\.jpg: not an image"):
            fn(tmp_path / "text.jpg")


def test_corrupt_and_truncated(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    cv2.imwrite(str(tmp_path / "full.jpg"), rng.integers(0, 255, (200, 200, 3), dtype=np.uint8))
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) * 6 // 10])
    assert image_size(tmp_path / "cut.jpg") == (200, 200)  # the header survives…
    with pytest.raises(ImageError, match=r"cut\.jpg: corrupt or truncated"):
        read_image(tmp_path / "cut.jpg")  # …but a full decode fails
    (tmp_path / "junk.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(rng.integers(0, 255, 500, dtype=np.uint8)))
    with pytest.raises(ImageError, match=r"junk\.jpg"):
        read_image(tmp_path / "junk.jpg")
    cv2.imwrite(str(tmp_path / "full.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    png = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(ImageError, match=r"cut\.png"):
        read_image(tmp_path / "cut.png")


@pytest.mark.parametrize("side", [12_000, 20_000])  # 144 MP (our limit) and 400 MP (Pillow's own)
def test_decompression_bomb(tmp_path: Path, side: int) -> None:
    assert side * side > MAX_PIXELS
    p = _png_header_only(tmp_path / "bomb.png", side, side)
    assert p.stat().st_size < 200
    for fn in (image_size, read_image):
        with pytest.raises(ImageError, match=r"bomb\.png: refused as a.*decompression bomb"):
            fn(p)


def test_sha256_streams(tmp_path: Path) -> None:
    data = bytes(range(256)) * 10_000
    (tmp_path / "f.bin").write_bytes(data)
    assert sha256_of(tmp_path / "f.bin", chunk=4096) == hashlib.sha256(data).hexdigest()
    with pytest.raises(ImageError, match="file not found"):
        sha256_of(tmp_path / "missing")
