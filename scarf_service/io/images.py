"""Decoding uploaded images, depth and confidence (PNG, JPEG, .npy) with size checks before decoding."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image

from scarf_service.errors import InvalidInputError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
NPY_MAGIC = b"\x93NUMPY"

Image.MAX_IMAGE_PIXELS = None  # we check sizes ourselves, from the header, before decoding
MAX_SIDE = 4096  # pixels, the largest image or depth side
HEADER_PROBE_BYTES = 256 * 1024  # a JPEG's frame header (SOF) lies within this prefix or the file is refused
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


class UnsupportedFormatError(InvalidInputError):
    """The bytes are not one of the accepted file formats (HTTP 415)."""


class ImageTooLargeError(InvalidInputError):
    """An image or depth map over the pixel limits, found from its header before decoding (HTTP 413)."""


def sniff_format(data: bytes) -> str:
    """'png' | 'jpeg' | 'npy' from the magic bytes, else UnsupportedFormatError."""
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(NPY_MAGIC):
        return "npy"
    raise UnsupportedFormatError("unrecognised file format (expected PNG, JPEG or .npy)")


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first JPEG frame header (SOF marker) in ``data``; None when ``data`` ends first."""
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise InvalidInputError("corrupt JPEG: bad marker")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > n:
                return None
            h = int.from_bytes(data[i + 5:i + 7], "big")
            w = int.from_bytes(data[i + 7:i + 9], "big")
            return w, h
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            raise InvalidInputError("corrupt JPEG: no frame header")
        i += 2 + seg
    return None


def header_size(prefix: bytes) -> tuple[int, int] | None:
    """(width, height) from the first bytes of a PNG, JPEG or .npy file; None when more bytes are needed."""
    if len(prefix) < 8:
        return None
    fmt = sniff_format(prefix)
    if fmt == "png":
        return (int.from_bytes(prefix[16:20], "big"), int.from_bytes(prefix[20:24], "big")) \
            if len(prefix) >= 24 else None
    if fmt == "jpeg":
        return jpeg_size(prefix)
    if len(prefix) < 10 or len(prefix) < 10 + int.from_bytes(prefix[8:10], "little"):
        return None
    return image_size(prefix)


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the file header without decoding pixels."""
    fmt = sniff_format(data)
    if fmt == "png":
        if len(data) < 24:
            raise InvalidInputError("truncated PNG")
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if fmt == "npy":
        shape = _npy_header(data)[0]
        if len(shape) < 2:
            raise InvalidInputError(f".npy array must be 2-D, got shape {shape}")
        return int(shape[1]), int(shape[0])
    size = jpeg_size(data)
    if size is not None:
        return size
    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.size
    except Exception as e:  # PIL raises many types for corrupt data
        raise InvalidInputError(f"cannot read JPEG header: {e}") from None


def verify_png(data: bytes, what: str = "image") -> None:
    """Structural check of a whole PNG: every chunk complete with a matching CRC-32, IHDR first, at least one
    IDAT, IEND last. Catches truncation and transport corruption without decoding (microseconds, not the
    milliseconds of a decode). Raises InvalidInputError naming ``what``."""
    n = len(data)
    i = len(PNG_MAGIC)
    first = True
    seen_idat = False
    while True:
        if i + 12 > n:
            raise InvalidInputError(f"{what}: truncated PNG (no IEND chunk)")
        length = int.from_bytes(data[i:i + 4], "big")
        ctype = data[i + 4:i + 8]
        end = i + 12 + length
        if length > 0x7FFFFFFF or end > n:
            raise InvalidInputError(f"{what}: truncated PNG (chunk {ctype!r} runs past the end)")
        crc = int.from_bytes(data[end - 4:end], "big")
        if zlib.crc32(data[i + 4:end - 4]) != crc:
            raise InvalidInputError(f"{what}: corrupt PNG (CRC mismatch in chunk {ctype!r})")
        if first and ctype != b"IHDR":
            raise InvalidInputError(f"{what}: corrupt PNG (first chunk is not IHDR)")
        first = False
        seen_idat |= ctype == b"IDAT"
        i = end
        if ctype == b"IEND":
            break
    if not seen_idat:
        raise InvalidInputError(f"{what}: PNG without image data (no IDAT chunk)")


def _check_huffman_tables(seg: bytes, what: str) -> None:
    """The Huffman tables of one DHT segment (without its marker and length) are well formed: each gives code
    counts for lengths 1-16 that form a prefix code (Kraft sum at most 1, at most 256 symbols) and its symbols
    fit in the segment."""
    i = 0
    while i < len(seg):
        if i + 17 > len(seg) or seg[i] >> 4 > 1 or seg[i] & 0x0F > 3:
            raise InvalidInputError(f"{what}: corrupt JPEG (bad Huffman table header)")
        counts = seg[i + 1:i + 17]
        total = sum(counts)
        kraft = sum(c << (16 - length) for length, c in enumerate(counts, start=1))
        if total > 256 or kraft > 1 << 16 or i + 17 + total > len(seg):
            raise InvalidInputError(f"{what}: corrupt JPEG (impossible Huffman code lengths)")
        i += 17 + total


def verify_jpeg(data: bytes, what: str = "image") -> None:
    """Structural check of a whole JPEG: the marker segments up to the first start-of-scan are complete, a
    frame header precedes it, scan data follows, and the file ends with the end-of-image marker (trailing
    zero padding allowed), and its Huffman tables form prefix codes. Catches truncation and corrupt tables without
    decoding (corrupt entropy-coded data is found only by decoding: the submap job then fails for good and the
    keyframe can be replaced with If-Match). Raises InvalidInputError naming ``what``."""
    n = len(data)
    i = 2
    sof = False
    while True:
        if i + 4 > n:
            raise InvalidInputError(f"{what}: truncated JPEG (ends before the image data)")
        if data[i] != 0xFF:
            raise InvalidInputError(f"{what}: corrupt JPEG (bad marker)")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):
            i += 2
            continue
        if marker == 0xD9:
            raise InvalidInputError(f"{what}: corrupt JPEG (end of image before any scan)")
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if seg < 2 or i + 2 + seg > n:
            raise InvalidInputError(f"{what}: truncated JPEG (segment runs past the end)")
        if marker == 0xC4:
            _check_huffman_tables(data[i + 4:i + 2 + seg], what)
        sof |= marker in _JPEG_SOF
        i += 2 + seg
        if marker == 0xDA:
            break
    if not sof:
        raise InvalidInputError(f"{what}: corrupt JPEG (no frame header before the scan)")
    tail = data.rstrip(b"\x00")
    if len(tail) < i + 2 or not tail.endswith(b"\xff\xd9"):
        raise InvalidInputError(f"{what}: truncated JPEG (no end-of-image marker)")


def verify_file(data: bytes, what: str) -> str:
    """Sniff the format and check a PNG or JPEG structurally (``verify_png`` / ``verify_jpeg``; a .npy is checked
    when decoded). Returns the format."""
    fmt = sniff_format(data)
    if fmt == "png":
        verify_png(data, what)
    elif fmt == "jpeg":
        verify_jpeg(data, what)
    return fmt


def _npy_header(data: bytes) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        f = io.BytesIO(data)
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        return shape, fortran, dtype
    except Exception as e:
        raise InvalidInputError(f"bad .npy header: {e}") from None


def check_pixels(data: bytes, max_pixels: int, what: str) -> tuple[int, int]:
    """Read (w, h) from the header and refuse images over ``max_pixels`` or over 4096 on a side."""
    w, h = image_size(data)
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"{what}: empty image ({w}x{h})")
    check_limits(w, h, max_pixels, what)
    return w, h


def check_limits(w: int, h: int, max_pixels: int, what: str) -> None:
    """Raise ImageTooLargeError when ``w x h`` is over ``max_pixels`` or over MAX_SIDE on a side."""
    if w * h > max_pixels or max(w, h) > MAX_SIDE:
        raise ImageTooLargeError(f"{what}: {w}x{h} exceeds the limit of {MAX_SIDE}x{MAX_SIDE} / {max_pixels} pixels")


def decode_image(data: bytes) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB."""
    fmt = sniff_format(data)
    if fmt not in ("png", "jpeg"):
        raise UnsupportedFormatError("image must be PNG or JPEG")
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as e:
        raise InvalidInputError(f"cannot decode image: {e}") from None


def _load_npy(data: bytes, what: str) -> np.ndarray:
    """A .npy array (no pickles); InvalidInputError naming ``what`` when it is truncated or malformed."""
    try:
        return np.asarray(np.load(io.BytesIO(data), allow_pickle=False))
    except Exception as e:  # numpy raises ValueError, EOFError, OSError for bad files
        raise InvalidInputError(f"cannot read {what} .npy: {e}") from None


def _load_png(data: bytes, what: str) -> np.ndarray:
    """A PNG's pixels, after ``verify_png``; InvalidInputError naming ``what`` when it cannot be decoded."""
    verify_png(data, what)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im)
    except Exception as e:
        raise InvalidInputError(f"cannot decode {what} PNG: {e}") from None


def decode_depth(data: bytes, depth_scale: float = 1000.0, strict: bool = False) -> np.ndarray:
    """16-bit PNG (units of ``depth_scale`` per metre, 0 invalid) or float32 .npy (metres) -> (H, W) float32 m.

    Non-finite or negative values become 0 (invalid); 65535 in PNGs (Kinect "no reading") too. ``strict`` (an
    upload): an 8-bit PNG is refused (at most 255 units: 0.255 m at the default scale, a wrong export); stored
    keyframes of before that check still decode.
    """
    fmt = sniff_format(data)
    if fmt == "npy":
        arr = _load_npy(data, "depth")
        if arr.ndim != 2 or arr.dtype.kind != "f":
            raise InvalidInputError(f"depth .npy must be 2-D float, got {arr.dtype} {arr.shape}")
        d = arr.astype(np.float32)
    elif fmt == "png":
        raw = _load_png(data, "depth")
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32, np.uint8):
            raise InvalidInputError(f"depth PNG must be single-channel 16-bit, got {raw.dtype} {raw.shape}")
        if strict and raw.dtype == np.uint8:
            raise InvalidInputError("depth PNG must be 16-bit, got 8-bit (at most 255 units of meta.depth_scale)")
        if depth_scale <= 0:
            raise InvalidInputError("depth_scale must be positive")
        d = raw.astype(np.float32) / np.float32(depth_scale)
        d[raw == 65535] = 0.0
    else:
        raise UnsupportedFormatError("depth must be a 16-bit PNG or a float32 .npy")
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def decode_confidence(data: bytes) -> np.ndarray:
    """float32 .npy or 8/16-bit PNG -> (H, W) float32 (PNG values scaled to [0, 1])."""
    fmt = sniff_format(data)
    if fmt == "npy":
        arr = _load_npy(data, "confidence")
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise InvalidInputError(f"confidence .npy must be 2-D numeric, got {arr.dtype} {arr.shape}")
        c = arr.astype(np.float32)
    elif fmt == "png":
        raw = _load_png(data, "confidence")
        if raw.ndim != 2:
            raise InvalidInputError("confidence PNG must be single-channel")
        c = raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0)
    else:
        raise UnsupportedFormatError("confidence must be a .npy or PNG")
    c[~np.isfinite(c) | (c < 0)] = 0.0
    return c


def encode_png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_jpeg(image: np.ndarray, quality: int = 92) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def encode_depth_png(depth_m: np.ndarray, depth_scale: float = 1000.0) -> bytes:
    d = np.clip(np.rint(np.nan_to_num(depth_m) * depth_scale), 0, 65534).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(d).save(buf, format="PNG")
    return buf.getvalue()
