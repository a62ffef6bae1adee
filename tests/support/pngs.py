"""Hostile PNGs, made fast: decompression bombs (a small file whose pixel data inflates to
gigabytes), broken files, and images of the wrong kind."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from service.core.images import PNG_SIGNATURE

_COLOUR = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> PNG colour type


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def zeros_zlib(size: int, piece: int = 1 << 20) -> bytes:
    """A zlib stream of ``size`` zero bytes in about size/1000 bytes, without compressing
    them all: after a full flush the compressor starts afresh, so every piece of zeros
    compresses to the same bytes, which are repeated; then the end and the checksum."""
    compressor = zlib.compressobj(9)
    head = compressor.compress(bytes(piece)) + compressor.flush(zlib.Z_FULL_FLUSH)
    body = compressor.compress(bytes(piece)) + compressor.flush(zlib.Z_FULL_FLUSH)
    rest = size % piece
    tail_body = b""
    if rest:
        tail_body = compressor.compress(bytes(rest)) + compressor.flush(zlib.Z_FULL_FLUSH)
    end = compressor.flush(zlib.Z_FINISH)[:-4]
    pieces = size // piece
    if pieces == 0:
        return zlib.compress(bytes(size), 9)
    adler = ((size % 65521) << 16) | 1  # Adler-32 of zeros: a = 1, b = size
    return head + body * (pieces - 1) + tail_body + end + struct.pack(">I", adler)


def _png(ihdr: bytes, idat: bytes) -> bytes:
    return PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def bomb(
    width: int, height: int, *, channels: int = 3, depth: int = 8, interlaced: bool = False
) -> bytes:
    """A valid PNG of zeros: tiny on the wire, ``width * height * channels`` bytes decoded."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, _COLOUR[channels], 0, 0, int(interlaced))
    if interlaced:
        size = 0
        for row0, col0, drow, dcol in ((0, 0, 8, 8), (0, 4, 8, 8), (4, 0, 8, 4), (0, 2, 4, 4),
                                       (2, 0, 4, 2), (0, 1, 2, 2), (1, 0, 2, 1)):
            rows = (height - row0 + drow - 1) // drow
            cols = (width - col0 + dcol - 1) // dcol
            if rows > 0 and cols > 0:
                size += rows * (1 + (cols * channels * depth + 7) // 8)
    else:
        size = height * (1 + (width * channels * depth + 7) // 8)
    return _png(ihdr, zeros_zlib(size))


def header_only_bomb(width: int, height: int) -> bytes:
    """The issue's 'zero IDAT' bomb: a huge header and almost no pixel data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return _png(ihdr, zlib.compress(b""))


def random_png(
    width: int, height: int, *, channels: int = 3, depth: int = 8, seed: int = 0
) -> bytes:
    """A real image of noise (``cv2`` writes 16-bit and grey/RGBA too)."""
    import cv2

    rng = np.random.default_rng(seed)
    dtype = np.uint16 if depth == 16 else np.uint8
    shape = (height, width) if channels == 1 else (height, width, channels)
    ok, buf = cv2.imencode(".png", rng.integers(0, 2**depth, shape, dtype=dtype))
    assert ok
    return bytes(buf.tobytes())


def jpeg(width: int = 48, height: int = 48) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
    assert ok
    return bytes(buf.tobytes())


def lying_png(inflated: int, *, width: int = 1, height: int = 1) -> bytes:
    """A PNG whose header says ``width`` x ``height`` (RGB) while its image data inflates to
    ``inflated`` bytes: a bomb that no header check sees."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return _png(ihdr, zeros_zlib(inflated))
