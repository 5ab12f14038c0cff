"""JPEG decoding without libjpeg's stderr chatter: ``decode`` (cv2.imdecode, None when the bytes do not decode)
and ``decodes`` (the reduced-scale check ``store.verify`` and the readers' frame policy make). Below both the
readers (``sources``) and the store, which share it."""

from __future__ import annotations

import contextlib
import os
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
