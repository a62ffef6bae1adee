"""PNG decoding and encoding with checks that name what is wrong."""

from __future__ import annotations

import hashlib
import io
import struct
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from isal import isal_zlib
from PIL import Image, UnidentifiedImageError

from service.core.errors import Unprocessable

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Every PNG ends with an IEND chunk; a truncated upload lacks it, which libpng may not notice.
PNG_IEND = b"IEND\xaeB`\x82"
# The most pixels any stored image may have (a 4096 px camera's frame): a default bound for
# decoding images that were checked against a tighter one when they were uploaded.
MAX_DECODE_PIXELS = 4096 * 4096


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_png(data: bytes, what: str) -> None:
    if not data.startswith(PNG_SIGNATURE):
        raise Unprocessable(f"{what} is not a PNG image (first bytes {data[:8]!r}).")
    if not data.rstrip(b"\x00").endswith(PNG_IEND):
        raise Unprocessable(f"{what} is a truncated PNG ({len(data)} bytes, no IEND chunk).")


@dataclass(frozen=True)
class PngInfo:
    width: int
    height: int
    channels: int
    bit_depth: int
    interlaced: bool = False


_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # PNG colour type -> samples per pixel
# Inflate in pieces of this size, so checking a PNG holds at most this much pixel data.
_INFLATE_PIECE = 1 << 20
# isal's stubs declare its error as an instance; at run time it is the exception class.
_InflateError: type[Exception] = isal_zlib.error  # type: ignore[assignment]
# Adam7 passes: (first row, first column, row step, column step).
_ADAM7 = (
    (0, 0, 8, 8),
    (0, 4, 8, 8),
    (4, 0, 8, 4),
    (0, 2, 4, 4),
    (2, 0, 4, 2),
    (0, 1, 2, 2),
    (1, 0, 2, 1),
)


def png_header(data: bytes, what: str = "image", *, max_pixels: int) -> PngInfo:
    """The PNG's header, read without inflating any pixel data (Pillow's lazy ``open``, with
    its decompression-bomb guard); 422 for a non-PNG, a corrupt header or more than
    ``max_pixels`` pixels. Call it before anything that decodes."""
    _check_png(data, what)
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise Unprocessable(f"{what} is a PNG whose first chunk is not IHDR.")
    width, height, depth, colour, _compression, _filter, interlace = struct.unpack_from(
        ">IIBBBBB", data, 16
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data), formats=["PNG"]) as image:
                # Pillow checked the IHDR (CRC included); its mode hides the bit depth.
                if image.size != (width, height):
                    raise ValueError(f"IHDR says {width}x{height}, Pillow {image.size}")
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise Unprocessable(f"{what} is refused: {width}x{height} px ({exc})") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, struct.error) as exc:
        raise Unprocessable(f"{what} has a corrupt PNG header ({exc}).") from exc
    if colour not in _CHANNELS:
        raise Unprocessable(f"{what} has an unknown PNG colour type {colour}.")
    if width * height > max_pixels:
        raise Unprocessable(
            f"{what} is {width}x{height} px ({width * height} pixels); at most {max_pixels} "
            "are accepted here."
        )
    return PngInfo(width, height, _CHANNELS[colour], depth, bool(interlace))


def check_size(info: PngInfo, width: int, height: int, what: str, why: str) -> None:
    if (info.width, info.height) != (width, height):
        raise Unprocessable(f"{what} is {info.width}x{info.height} px; {why} is {width}x{height}.")


def _row_starts(info: PngInfo) -> npt.NDArray[np.int64]:
    """Byte offsets of every scanline's filter byte in the inflated data."""
    bits = info.channels * info.bit_depth
    passes = _ADAM7 if info.interlaced else ((0, 0, 1, 1),)
    strides = []
    for row0, col0, drow, dcol in passes:
        rows = (info.height - row0 + drow - 1) // drow
        cols = (info.width - col0 + dcol - 1) // dcol
        if rows > 0 and cols > 0:
            strides.append(np.full(rows, 1 + (cols * bits + 7) // 8, np.int64))
    lengths = np.concatenate(strides) if strides else np.zeros(0, np.int64)
    return np.concatenate(([0], np.cumsum(lengths)))  # the last entry is the total size


def inspect_png(data: bytes, what: str = "image", *, max_pixels: int) -> PngInfo:
    """Check a PNG completely without reconstructing its pixels: the header first (refused
    over ``max_pixels`` before anything is inflated), every chunk's CRC, the IEND, and that
    the compressed data inflates to exactly the size the header promises with valid row
    filters. The data is inflated in bounded pieces and never held whole, so a
    decompression bomb costs time bounded by ``max_pixels``, not memory. About 3x faster
    than a full decode, which is what the frame store needs."""
    info = png_header(data, what, max_pixels=max_pixels)
    view, pos, idat = memoryview(data), 8, []  # slices of a memoryview copy nothing
    while pos + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        body = view[pos + 8 : pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise Unprocessable(f"{what} is a truncated PNG (chunk {kind!r} cut short).")
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if isal_zlib.crc32(body, isal_zlib.crc32(kind)) != crc:
            raise Unprocessable(f"{what} is a corrupt PNG (bad CRC in chunk {kind!r}).")
        if kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if not idat:
        raise Unprocessable(f"{what} is a PNG without IDAT.")
    starts = _row_starts(info)
    expected = int(starts[-1])
    # ISA-L inflates the same DEFLATE stream 2.4x faster than zlib (the frame store's
    # largest cost: benchmarks/ingest.py), with the same bounded-piece interface. The IDAT
    # chunks are one stream: joined (no bigger than the upload), it inflates in a call or a
    # few rather than one or more per chunk (encoders write 8-KiB chunks), each call
    # releasing the GIL the other requests need.
    inflater, produced = isal_zlib.decompressobj(), 0
    pending = b"".join(idat)
    try:
        while pending:
            out = inflater.decompress(pending, _INFLATE_PIECE)
            pending = inflater.unconsumed_tail
            if produced + len(out) > expected:
                raise Unprocessable(
                    f"{what} inflates to more than the {expected} bytes of pixel data "
                    f"a {info.width}x{info.height} PNG holds."
                )
            lo, hi = np.searchsorted(starts[:-1], [produced, produced + len(out)])
            if hi > lo:
                filters = np.frombuffer(out, np.uint8)[starts[lo:hi] - produced]
                if int(filters.max()) > 4:
                    raise Unprocessable(f"{what} has an invalid PNG row filter.")
            produced += len(out)
            if inflater.eof or not out:
                break
    except _InflateError as exc:
        raise Unprocessable(f"{what} has corrupt PNG image data ({exc}).") from exc
    if produced != expected or not inflater.eof:
        raise Unprocessable(
            f"{what} holds {produced} bytes of pixel data; a {info.width}x{info.height} PNG "
            f"needs {expected}."
        )
    return info


def _decode(
    data: bytes, what: str, max_pixels: int, size: tuple[int, int] | None
) -> npt.NDArray[np.uint8]:
    # Header, chunks and the inflated size, checked in bounded pieces before libpng sees the
    # data: a header may lie (1 x 1 with gigabytes of image data behind it).
    info = inspect_png(data, what, max_pixels=max_pixels)
    if size is not None:
        check_size(info, size[0], size[1], what, "the size it must have")
    array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise Unprocessable(f"{what} could not be decoded as PNG ({len(data)} bytes).")
    return np.asarray(array)


def decode_rgb_png(
    data: bytes,
    what: str = "image",
    *,
    max_pixels: int = MAX_DECODE_PIXELS,
    size: tuple[int, int] | None = None,
) -> npt.NDArray[np.uint8]:
    """RGB uint8 (H, W, 3) from PNG bytes; 422 for anything else, for more than
    ``max_pixels`` pixels or, given ``size`` (width, height), another size: all refused
    from the header before any pixel is decoded."""
    array = _decode(data, what, max_pixels, size)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise Unprocessable(
            f"{what} must be 8-bit RGB; got dtype {array.dtype} with shape {array.shape}."
        )
    return np.ascontiguousarray(array[:, :, ::-1])


def decode_label_png(
    data: bytes,
    what: str = "label mask",
    *,
    max_pixels: int = MAX_DECODE_PIXELS,
    size: tuple[int, int] | None = None,
) -> npt.NDArray[np.uint8]:
    """Class ids uint8 (H, W) from a single-channel 8-bit PNG; 422 for anything else (the
    bounds as for :func:`decode_rgb_png`)."""
    array = _decode(data, what, max_pixels, size)
    if array.dtype != np.uint8 or array.ndim != 2:
        raise Unprocessable(
            f"{what} must be a single-channel 8-bit PNG of class ids; got dtype {array.dtype} "
            f"with shape {array.shape}."
        )
    return np.asarray(array, np.uint8)


def encode_png(array: npt.NDArray[np.uint8], *, rgb: bool = True, level: int = 1) -> bytes:
    """PNG bytes of an RGB (H, W, 3) or single-channel (H, W) uint8 array."""
    image = array[:, :, ::-1] if rgb and array.ndim == 3 else array
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, level]
    )
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())
