"""JPEG frames: validity checks without decoding, size from the SOF marker, and the one encode path for raw frames."""

from __future__ import annotations

import math

import numpy as np

from ..core.jpeg import decode, decodes, structure_problem

SOI = b"\xff\xd8"
EOI = b"\xff\xd9"
# start-of-frame markers that carry the image size (baseline, progressive, lossless, ...; not DHT/JPG/DAC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def strip_padding(raw: bytes) -> bytes | None:
    """A JPEG stored in a fixed-length zero-padded string, cut right after its end marker; None if it has none.

    Zero bytes are stripped from the end only: a JPEG always ends with FF D9, so trailing zeros are padding.
    """
    b = raw.rstrip(b"\x00")
    if b.endswith(EOI):
        return b
    end = b.rfind(EOI)
    return b[: end + 2] if end > 0 else None


def is_complete(b: bytes) -> bool:
    """Starts with SOI and ends with EOI (a cheap test that catches truncated and non-JPEG data)."""
    return len(b) > 4 and b.startswith(SOI) and b.endswith(EOI)



def center_crop(img: np.ndarray, aspect: float) -> np.ndarray:
    """Largest centred crop with width/height == aspect."""
    h, w = img.shape[:2]
    if w / h > aspect:
        nw = int(round(h * aspect))
        x0 = (w - nw) // 2
        return img[:, x0 : x0 + nw]
    nh = int(round(w / aspect))
    y0 = (h - nh) // 2
    return img[y0 : y0 + nh]


def parse_aspect(spec) -> float | None:
    """'4:3' -> 1.333..; a number -> itself; None/false/'none'/'' -> None (no crop). Anything else: ValueError."""
    if spec is None or spec is False or (isinstance(spec, str) and spec.strip().lower() in ("", "none")):
        return None
    if isinstance(spec, bool) or not isinstance(spec, (int, float, str)):
        raise ValueError(f"images.crop must be a ratio like \"4:3\" or a number, got {spec!r}")
    if isinstance(spec, str):
        try:
            a, b = (float(x) for x in spec.strip().split(":"))  # not exactly two numbers: ValueError
        except ValueError:
            a = b = math.nan
        if not (math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0):
            raise ValueError(f"images.crop must be a ratio like \"4:3\" (width:height, both positive), got {spec!r}")
        value = a / b
    else:
        try:
            value = float(spec)
        except OverflowError:
            value = math.inf
    if not (math.isfinite(value) and 0.1 <= value <= 10.0):
        # an unquoted 4:3 in a YAML file is the base-60 number 243 (YAML 1.1)
        raise ValueError(f"images.crop {spec!r} is not a plausible width/height ratio (0.1 to 10); write a ratio as "
                         f"\"4:3\", in quotes for YAML 1.1 tools (they read an unquoted 4:3 as the number 243)")
    return value


class FrameError(ValueError):
    """A frame the policy cannot take; the text says why (the reader adds the file and the frame)."""


class FramePolicy:
    """What happens to each frame: copied as is, or (crop/resize set) decoded once, transformed, encoded once."""

    def __init__(self, images_cfg: dict | None):
        cfg = dict(images_cfg or {})
        self.aspect = parse_aspect(cfg.get("crop"))
        size = cfg.get("resize")
        self.size = (int(size[0]), int(size[1])) if size else None  # (width, height)
        self.quality = int(cfg.get("quality", 95))
        # byte-copied frames get the structural check (core.jpeg.structure_problem: whatever libjpeg would refuse,
        # found at copy speed), so a frame `verify` would fail never gets in; decode_check adds a decode at 1/8
        # scale (the check `verify` makes), about 20 times the cost
        self.decode_check = bool(cfg.get("decode_check", False))
        if not 1 <= self.quality <= 100:
            raise ValueError(f"images.quality must be in 1..100 (got {self.quality})")

    @property
    def copies(self) -> bool:
        return self.aspect is None and self.size is None

    def transform(self, img: np.ndarray) -> np.ndarray:
        import cv2

        if self.aspect is not None:
            img = center_crop(img, self.aspect)
        if self.size is not None and (img.shape[1], img.shape[0]) != self.size:
            img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
        return img

    def encode(self, bgr_or_gray: np.ndarray) -> bytes:
        """Encode a BGR (or single-channel) array once, after the crop/resize policy."""
        import cv2

        img = self.transform(bgr_or_gray)
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img), [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise ValueError("OpenCV could not encode the frame as JPEG")
        return buf.tobytes()

    def from_jpeg(self, b: bytes) -> bytes:
        """A JPEG frame after the policy: the same bytes when copying (after the structural check, and with
        ``decode_check`` a decode at 1/8 scale); decoded, transformed and encoded otherwise. Raises
        :class:`FrameError` saying why when the frame would not decode."""
        if self.copies:
            why = structure_problem(b)
            if why is not None:
                raise FrameError(why)
            if self.decode_check and not decodes(b):
                raise FrameError("libjpeg refuses to decode it")
            return b
        img = decode(b)
        if img is None:
            raise FrameError(structure_problem(b) or "libjpeg refuses to decode it")
        return self.encode(img)

    def output_size(self, width: int, height: int) -> tuple[int, int]:
        w, h = width, height
        if self.aspect is not None:
            if w / h > self.aspect:
                w = int(round(h * self.aspect))
            else:
                h = int(round(w / self.aspect))
        if self.size is not None:
            w, h = self.size
        return w, h

    def describe(self) -> dict:
        return {"crop": None if self.aspect is None else round(self.aspect, 6),
                "resize": list(self.size) if self.size else None,
                "reencoded": not self.copies, "quality": None if self.copies else self.quality}
