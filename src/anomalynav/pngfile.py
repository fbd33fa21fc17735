"""Reading PNG files so that a damaged one is one InputError naming it, and nothing else.

``cv2.imread`` returns None for a file it cannot decode, but libpng first prints its own
lines on stderr ("libpng error: bad adaptive filter value"): the one-line contract breaks.
Every chunk's CRC is therefore checked before decoding; a file that passes decodes quietly.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np

from anomalynav.errors import InputError, check_regular

__all__ = ["damaged_png", "read_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _complete(data: memoryview) -> bool:
    """Whether every chunk of a PNG is whole with a matching CRC, up to its IEND chunk."""
    pos = len(_SIGNATURE)
    while pos + 12 <= len(data):
        end = pos + 12 + int.from_bytes(data[pos:pos + 4], "big")
        if end > len(data):
            return False
        if zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return False
        if data[pos + 4:pos + 8] == b"IEND":
            return True
        pos = end
    return False


def damaged_png(data: bytes | np.ndarray) -> bool:
    """Whether ``data`` starts like a PNG but is truncated or fails a CRC (libpng would
    print on stderr while decoding it); other data (a JPEG, say) is not judged here."""
    view = memoryview(np.ascontiguousarray(np.frombuffer(data, np.uint8)))
    return bytes(view[:len(_SIGNATURE)]) == _SIGNATURE and not _complete(view)


def read_png(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED, *, what: str = "PNG"
             ) -> np.ndarray:
    """Decode the PNG file ``path`` with OpenCV ``flags``; InputError naming it otherwise.

    ``what`` names the file's role in the messages ("frame file", "patch file").
    """
    check_regular(path, what)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"missing {what}", path) from None
    except OSError as exc:
        raise InputError(f"unreadable {what} ({exc.strerror})", path) from None
    if not data.startswith(_SIGNATURE):
        raise InputError(f"unreadable {what}: cannot decode it (not a PNG file)", path)
    if not _complete(memoryview(data)):
        raise InputError(f"unreadable {what}: cannot decode it (truncated or damaged)", path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError(f"unreadable {what}: cannot decode it", path)
    return img
