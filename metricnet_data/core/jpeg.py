"""JPEG decoding without libjpeg's stderr chatter: ``decode`` (cv2.imdecode, None when the bytes do not decode)
and ``decodes`` (the reduced-scale check ``store.verify`` and the readers' frame policy make). Below both the
readers (``sources``) and the store, which share it."""

from __future__ import annotations

import contextlib
import os
import struct
import threading

import numpy as np


_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def quiet_stderr():
    """Silence file descriptor 2 for a moment: libjpeg prints its warnings ("unknown JFIF revision", "Corrupt
    JPEG data: ...") straight to stderr, below Python; a frame that does not decode is reported by us instead."""
    with _STDERR_LOCK:
        try:
            saved = os.dup(2)
        except OSError:
            yield
            return
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def decode(b: bytes, flags: int | None = None):
    """cv2.imdecode without libjpeg's stderr chatter; None when the bytes do not decode."""
    import cv2

    with quiet_stderr():
        try:
            return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
        except cv2.error:  # e.g. more pixels than OPENCV_IO_MAX_IMAGE_PIXELS (metricnet_data/__init__.py)
            return None


def decodes(b: bytes) -> bool:
    """Whether a JPEG decodes: the check ``verify`` makes, at 1/8 scale (the entropy-coded body is still read in
    full, so a corrupt body fails; about a tenth of the cost of a full decode)."""
    import cv2

    return len(b) > 4 and decode(b, cv2.IMREAD_REDUCED_COLOR_8) is not None


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
MAX_FRAME_PIXELS = 8192 * 8192  # what a frame header may declare (every camera here is far smaller); OpenCV's cap


def jpeg_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) read from the first SOF marker, or None when the header is not a readable JPEG."""
    if not b.startswith(b"\xff\xd8"):
        return None
    i, n = 2, len(b)
    while i + 4 <= n:
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", b[i + 2 : i + 4])
        if marker in _SOF:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", b[i + 5 : i + 9])
            return int(w), int(h)
        if marker == 0xDA:  # start of scan before any SOF
            return None
        i += 2 + length
    return None


def frame_size_problem(b: bytes) -> str | None:
    """Why a frame's JPEG header is unusable (None when it is fine): it declares no size, a zero size, or more
    than :data:`MAX_FRAME_PIXELS` pixels (which decoding would refuse later, in ``features`` or ``train``)."""
    size = jpeg_size(b)
    if size is None:
        return "no readable JPEG header"
    w, h = size
    if w < 1 or h < 1:
        return f"its JPEG header declares {w}x{h} pixels"
    if w * h > MAX_FRAME_PIXELS:
        return f"its JPEG header declares {w}x{h} pixels, more than the {MAX_FRAME_PIXELS:,} a frame may have"
    return None
