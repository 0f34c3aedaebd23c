"""Cheap checks of image files from their first and last bytes, without decoding them.

A long run (`mvdepth sequence` over thousands of frames) checks every file it will read before it
writes anything, so that a missing, empty, truncated or mislabelled file is reported at once rather
than hours later. PNG and JPEG headers are parsed (size, bit depth, channels); a PNG without its
IEND chunk or a JPEG without its end-of-image marker is truncated. Other formats are only checked
for being a non-empty file here and are fully checked when decoded.

Parsed by hand rather than by Pillow's `Image.open` (not a dependency): Pillow opens a 16-bit RGB
PNG as 8-bit RGB (its bit depth, which the depth-map check needs, is not in its public API), the
end-marker check needs the file's tail anyway, and this is 1.5-2.2x faster per header
(`benchmarks/io_formats.py`).
"""
from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from pathlib import Path

from .errors import file_error

MAX_PIXELS = 1 << 30  # OpenCV's default CV_IO_MAX_IMAGE_PIXELS: larger images are refused by imdecode
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels (palette decodes to colour)
# Start-of-frame markers hold the size: C0-CF except C4 (DHT), C8 (JPG) and CC (DAC).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # markers without a length field
# Other formats OpenCV decodes whatever the file is called (BMP, TIFF, WebP, GIF, PNM, EXR).
_OTHER_MAGICS = (b"BM", b"II*\x00", b"MM\x00*", b"RIFF", b"GIF8", b"P1", b"P2", b"P3", b"P4", b"P5", b"P6", b"P7",
                 b"\x76\x2f\x31\x01")
_TAIL_BYTES = 4096  # where the end marker is looked for (some writers append a few bytes)


@dataclass(frozen=True)
class ImageHeader:
    """What a header says: size in pixels, bits per channel, channels, and the format name."""

    width: int
    height: int
    bit_depth: int
    channels: int
    format: str  # "png" | "jpeg"
    orientation: int = 1  # EXIF orientation (JPEG): 1 = as stored; 2-8 = mirrored and / or rotated for display


def _exif_orientation(app1: bytes) -> int:
    """The orientation tag (0x0112) of an APP1 segment's EXIF block; 1 where there is none or it is unreadable."""
    if not app1.startswith(b"Exif\x00\x00"):
        return 1
    tiff = app1[6:]
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None:
        return 1
    try:
        (ifd,) = struct.unpack(order + "I", tiff[4:8])
        (count,) = struct.unpack(order + "H", tiff[ifd:ifd + 2])
        for k in range(count):
            tag, kind = struct.unpack(order + "HH", tiff[ifd + 2 + 12 * k:ifd + 6 + 12 * k])
            if tag == 0x0112 and kind == 3:  # SHORT
                (value,) = struct.unpack(order + "H", tiff[ifd + 10 + 12 * k:ifd + 12 + 12 * k])
                return int(value) if 1 <= value <= 8 else 1
    except struct.error:
        return 1
    return 1


def _open_checked(path: Path):  # noqa: ANN202 - a binary file object
    if not path.exists():
        raise file_error(path, "file not found")
    if path.is_dir():
        raise file_error(path, "is a folder, expected a file")
    try:
        f = open(path, "rb")
    except OSError as e:
        raise file_error(path, f"cannot read: {e.strerror or e}") from None
    return f


def _tail(f, size: int) -> bytes:  # noqa: ANN001
    f.seek(max(0, size - _TAIL_BYTES))
    return f.read()


def _png(path: Path, f, size: int) -> ImageHeader:  # noqa: ANN001
    f.seek(0)
    head = f.read(33)  # signature, IHDR length + type + 13 bytes of data
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise file_error(path, "truncated or malformed PNG (no IHDR header)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    if colour_type not in _PNG_CHANNELS or bit_depth not in (1, 2, 4, 8, 16) or width == 0 or height == 0:
        raise file_error(path, f"malformed PNG header ({width}x{height}, {bit_depth}-bit, colour type {colour_type})")
    if b"IEND" not in _tail(f, size):
        raise file_error(path, "truncated PNG (no IEND end chunk)")
    return ImageHeader(width, height, max(bit_depth, 8), _PNG_CHANNELS[colour_type], "png")


def _jpeg(path: Path, f, size: int) -> ImageHeader:  # noqa: ANN001
    pos = 2
    found: ImageHeader | None = None
    orientation = 1
    while found is None:
        f.seek(pos)
        marker = f.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            raise file_error(path, "truncated or malformed JPEG (no frame header)")
        kind = marker[1]
        if kind == 0xFF:  # fill byte
            pos += 1
            continue
        if kind in _JPEG_STANDALONE:
            pos += 2
            continue
        if kind in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            raise file_error(path, "malformed JPEG (image data before the frame header)")
        length_bytes = f.read(2)
        if len(length_bytes) < 2:
            raise file_error(path, "truncated JPEG header")
        (length,) = struct.unpack(">H", length_bytes)
        if kind in _JPEG_SOF:
            sof = f.read(6)
            if len(sof) < 6:
                raise file_error(path, "truncated JPEG header")
            precision, height, width, channels = struct.unpack(">BHHB", sof)
            found = ImageHeader(width, height, precision, channels, "jpeg", orientation)
        elif kind == 0xE1 and length >= 2:  # APP1: EXIF, before the frame header
            orientation = max(orientation, _exif_orientation(f.read(min(length - 2, 65533))))
        elif length < 2:
            raise file_error(path, "malformed JPEG (bad segment length)")
        pos += 2 + length
    if found.width == 0 or found.height == 0:
        raise file_error(path, f"JPEG header gives a {found.width}x{found.height} image")
    if b"\xff\xd9" not in _tail(f, size):
        raise file_error(path, "truncated JPEG (no end-of-image marker)")
    return found


def _parse(path: Path, f, size: int) -> ImageHeader | None:  # noqa: ANN001
    if size == 0:
        raise file_error(path, "file is empty")
    f.seek(0)
    magic = f.read(8)
    if magic == _PNG_SIGNATURE:
        header = _png(path, f, size)
    elif magic[:2] == b"\xff\xd8":
        header = _jpeg(path, f, size)
    elif path.suffix.lower() in (".png", ".jpg", ".jpeg") and not magic.startswith(_OTHER_MAGICS):
        raise file_error(path, "not a readable image (its first bytes are no PNG, JPEG or other image format)")
    else:
        return None
    if header.width * header.height > MAX_PIXELS:
        raise file_error(path, f"is {header.width}x{header.height}, more than the {MAX_PIXELS} pixels "
                               "an image may have")
    return header


def read_header(path: str | Path) -> ImageHeader | None:
    """The header of a PNG or JPEG file; None for other formats. Missing, empty, truncated and
    malformed files and images over `MAX_PIXELS` raise `MvdepthError` naming the file."""
    path = Path(path)
    with _open_checked(path) as f:
        try:
            return _parse(path, f, f.seek(0, 2))
        except OSError as e:
            raise file_error(path, f"cannot read: {e.strerror or e}") from None


def header_from_bytes(path: str | Path, data: bytes) -> ImageHeader | None:
    """`read_header` of a file's contents already in memory (`path` names it in errors)."""
    return _parse(Path(path), io.BytesIO(data), len(data))


def check_colour_image(path: str | Path) -> ImageHeader | None:
    """`read_header`, refusing headers that `depth_io.read_rgb` cannot turn into RGB."""
    header = read_header(path)
    if header is not None and header.channels not in (1, 2, 3, 4):
        raise file_error(path, f"unsupported image with {header.channels} channels")
    return header


def check_depth_png(path: str | Path) -> ImageHeader | None:
    """`read_header` of a depth map; a PNG must be 16-bit single-channel (as `depth_io.read_depth_png`)."""
    header = read_header(path)
    if header is None:
        if Path(path).suffix.lower() == ".png":
            raise file_error(path, "is not a PNG file (no PNG signature)")
        return None
    if header.format != "png" or header.bit_depth != 16 or header.channels != 1:
        kind = f"{header.format.upper()}, {header.bit_depth}-bit, {header.channels} channel(s)"
        raise file_error(path, f"a depth PNG must be 16-bit single-channel, this one is {kind}")
    return header
