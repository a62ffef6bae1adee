"""PNG decoding and encoding with checks that name what is wrong."""

from __future__ import annotations

import hashlib
import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from service.core.errors import Unprocessable

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Every PNG ends with an IEND chunk; a truncated upload lacks it, which libpng may not notice.
PNG_IEND = b"IEND\xaeB`\x82"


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


_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # PNG colour type -> samples per pixel


def inspect_png(data: bytes, what: str = "image") -> PngInfo:
    """Check a PNG completely without reconstructing its pixels: signature, every chunk's
    CRC, the IHDR, the IEND, and that the compressed data inflates to exactly the size the
    header promises with valid row filters. About 3x faster than a full decode, which is
    what the frame store needs (perception decodes the frames it uses anyway)."""
    _check_png(data, what)
    pos, header, idat = 8, None, []
    while pos + 12 <= len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise Unprocessable(f"{what} is a truncated PNG (chunk {kind!r} cut short).")
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if zlib.crc32(kind + body) != crc:
            raise Unprocessable(f"{what} is a corrupt PNG (bad CRC in chunk {kind!r}).")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None or not idat:
        raise Unprocessable(f"{what} is a PNG without {'IHDR' if header is None else 'IDAT'}.")
    width, height, depth, colour, _compression, _filter, interlace = header
    if colour not in _CHANNELS:
        raise Unprocessable(f"{what} has an unknown PNG colour type {colour}.")
    info = PngInfo(width, height, _CHANNELS[colour], depth)
    if interlace:
        decode_rgb_png(data, what)  # Adam7 row layout: let the decoder check it
        return info
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        raise Unprocessable(f"{what} has corrupt PNG image data ({exc}).") from exc
    stride = 1 + (width * info.channels * depth + 7) // 8
    if len(raw) != stride * height:
        raise Unprocessable(
            f"{what} holds {len(raw)} bytes of pixel data; a {width}x{height} PNG needs "
            f"{stride * height}."
        )
    if height and int(np.frombuffer(raw, np.uint8)[::stride].max()) > 4:
        raise Unprocessable(f"{what} has an invalid PNG row filter.")
    return info


def decode_rgb_png(data: bytes, what: str = "image") -> npt.NDArray[np.uint8]:
    """RGB uint8 (H, W, 3) from PNG bytes; 422 for anything else."""
    _check_png(data, what)
    array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise Unprocessable(f"{what} could not be decoded as PNG ({len(data)} bytes).")
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise Unprocessable(
            f"{what} must be 8-bit RGB; got dtype {array.dtype} with shape {array.shape}."
        )
    return np.ascontiguousarray(array[:, :, ::-1])


def decode_label_png(data: bytes, what: str = "label mask") -> npt.NDArray[np.uint8]:
    """Class ids uint8 (H, W) from a single-channel 8-bit PNG; 422 for anything else."""
    _check_png(data, what)
    array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise Unprocessable(f"{what} could not be decoded as PNG ({len(data)} bytes).")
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
