"""Pictures without an imaging library: a 5 x 7 bitmap font for labels (capitals, digits and
a few signs) drawn into float RGB arrays, and an 8-bit RGB PNG writer (zlib)."""
from __future__ import annotations

import struct
import textwrap
import zlib
from pathlib import Path

import numpy as np

_GLYPHS = {  # 5x7 bitmaps, one row per hex digit pair, top row first (bit 4 = left column)
    "A": "0e11111f111111", "B": "1e11111e11111e", "C": "0e11101010110e", "D": "1e11111111111e",
    "E": "1f10101e10101f", "F": "1f10101e101010", "G": "0e11101711110f", "H": "1111111f111111",
    "I": "0e04040404040e", "K": "11121418141211", "L": "1010101010101f", "M": "111b1515111111",
    "N": "11191513111111", "O": "0e11111111110e", "P": "1e11111e101010", "R": "1e11111e141211",
    "S": "0f10100e01011e", "T": "1f040404040404", "U": "1111111111110e", "V": "11111111110a04",
    "W": "11111115151b11", "X": "11110a040a1111", "Y": "11110a04040404", "0": "0e11131519110e",
    "1": "040c040404040e", "2": "0e11010204081f", "3": "1f02040201110e", "4": "02060a121f0202",
    "5": "1f101e0101110e", "6": "0608101e11110e", "7": "1f010204080808", "8": "0e11110e11110e",
    "9": "0e11110f01020c", ".": "00000000000c0c", ",": "000000000c0408", "%": "18190204081303",
    ">": "08040201020408", "<": "02040810080402", "-": "0000001f000000", ":": "000c0c000c0c00",
    ";": "000c0c000c0408", "(": "02040808080402", ")": "08040202020408", "/": "00010204081000",
    "=": "00001f001f0000", "+": "0004041f040400", " ": "00000000000000",
}


def _glyph(ch: str) -> np.ndarray:
    code = _GLYPHS.get(ch.upper(), _GLYPHS[" "])
    rows = [int(code[2 * k:2 * k + 2], 16) for k in range(7)]
    return np.array([[(r >> (4 - c)) & 1 for c in range(5)] for r in rows], bool)


def draw_text(image: np.ndarray, text: str, row: int, col: int, scale: int = 2, colour=(0.1, 0.1, 0.1)) -> None:
    """Write ``text`` (capitals, digits, a few signs) into a float (H, W, 3) image in place."""
    for k, ch in enumerate(text):
        mask = np.kron(_glyph(ch), np.ones((scale, scale), bool))
        r, c = row, col + k * 6 * scale
        h, w = min(mask.shape[0], image.shape[0] - r), min(mask.shape[1], image.shape[1] - c)
        if h > 0 and w > 0 and r >= 0 and c >= 0:
            image[r:r + h, c:c + w][mask[:h, :w]] = colour


def text_width(text: str, scale: int = 2) -> int:
    return len(text) * 6 * scale


def wrap_text(text: str, width_px: int, scale: int = 2) -> list[str]:
    """``text`` broken at spaces into lines of at most ``width_px`` pixels."""
    return textwrap.wrap(text, max(1, width_px // (6 * scale))) or [""]


def png_bytes(image: np.ndarray, level: int = 6) -> bytes:
    """An (H, W, 3|4) uint8 image as the bytes of an 8-bit RGB / RGBA PNG (zlib ``level``)."""
    image = np.ascontiguousarray(image, np.uint8)
    h, w, c = image.shape
    if c not in (3, 4):
        raise ValueError(f"expected an (H, W, 3|4) image, got {image.shape}")
    raw = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * c)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2 if c == 3 else 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, level)) + chunk(b"IEND", b""))


def write_png(path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as an RGB PNG (8 bits, zlib level 6)."""
    path = Path(path)
    path.write_bytes(png_bytes(image))
    return path
