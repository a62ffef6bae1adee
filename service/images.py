"""PNG decoding and encoding with checks that name what is wrong."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import numpy.typing as npt

from service.errors import Unprocessable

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
    return array


def encode_png(array: npt.NDArray[np.uint8], *, rgb: bool = True, level: int = 1) -> bytes:
    """PNG bytes of an RGB (H, W, 3) or single-channel (H, W) uint8 array."""
    image = array[:, :, ::-1] if rgb and array.ndim == 3 else array
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, level]
    )
    if not ok:
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())
