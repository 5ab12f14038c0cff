"""Image preprocessing shared by training and inference: JPEG decode, 4:3 centre crop, resize, ImageNet norm.

The speed trick of the loaders is :func:`decode_jpeg`: libjpeg can decode a JPEG directly at 1/2, 1/4 or 1/8 of
its size by dropping DCT coefficients, which costs a fraction of a full decode. We read the frame size from the
JPEG header and pick the largest reduction whose 4:3 centre crop still covers the output size, so the final
resize only ever shrinks (never upsamples a reduced image).

:data:`PREPROCESS_CONFIG` describes all of it; checkpoints record it so inference preprocesses the same way.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CROP_ASPECT = (4, 3)  # width : height
METRICNET_SIZE = 224
POLICY_SIZE = 96

# EXIF orientation is ignored (as PIL, hence the NoMaD/GNM code, does); skipping it also saves the EXIF parse
_NO_EXIF = cv2.IMREAD_IGNORE_ORIENTATION
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8 | _NO_EXIF), (4, cv2.IMREAD_REDUCED_COLOR_4 | _NO_EXIF),
            (2, cv2.IMREAD_REDUCED_COLOR_2 | _NO_EXIF))

PREPROCESS_CONFIG = {
    "version": 1,
    "input": "RGB uint8 HxWx3 (decoded JPEGs are converted from OpenCV's BGR)",
    "crop": {"kind": "centre", "aspect_w_h": list(CROP_ASPECT),
             "rule": "w/h > 4/3: crop width int(h*4/3); else crop height int(w*3/4); offsets (excess)//2"},
    "resize": {"library": "opencv", "interpolation": "INTER_AREA when shrinking more than 2x, else INTER_LINEAR",
               "output": "square size x size (aspect not kept, as NoMaD/ViNT do)"},
    "normalise": {"scale": 1.0 / 255.0, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)},
    "output": "torch.float32 CHW, channels R,G,B",
    "sizes": {"metricnet": METRICNET_SIZE, "policy": POLICY_SIZE},
    "jpeg_decode": "cv2.imdecode with IMREAD_REDUCED_COLOR_8/4/2: the largest factor f such that the 4:3 centre "
                   "crop of the (floor(W/f), floor(H/f)) image is still >= size in both axes; else full decode; "
                   "EXIF orientation ignored",
}

_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame (not DHT, JPG, DAC)
_STANDALONE = frozenset(range(0xD0, 0xDA)) | {0x01}  # RSTn, SOI, EOI, TEM: no length field


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, or None when the header cannot be parsed."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 3 < n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker == 0xDA:  # start of scan before any frame header: malformed
            return None
        length = (data[i + 2] << 8) | data[i + 3]
        if marker in _SOF_MARKERS:
            if i + 8 >= n:
                return None
            h = (data[i + 5] << 8) | data[i + 6]
            w = (data[i + 7] << 8) | data[i + 8]
            return (w, h) if w > 0 and h > 0 else None
        i += 2 + length
    return None


def crop_box(width: int, height: int, aspect: tuple[int, int] = CROP_ASPECT) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the centre crop of a width x height image to the aspect ratio aspect = (aw, ah)."""
    aw, ah = aspect
    if width * ah > height * aw:  # too wide
        w, h = int(height * aw / ah), height
    else:
        w, h = width, int(width * ah / aw)
    return (width - w) // 2, (height - h) // 2, w, h


def _as_wh(target_size) -> tuple[int, int]:
    if isinstance(target_size, (int, np.integer)):
        return int(target_size), int(target_size)
    w, h = target_size
    return int(w), int(h)


def reduction_factor(width: int, height: int, target_size, aspect: tuple[int, int] | None = CROP_ASPECT) -> int:
    """The largest DCT reduction (8, 4, 2 or 1) keeping the (cropped) decoded image >= target_size (w, h)."""
    tw, th = _as_wh(target_size)
    for f, _ in _REDUCED:
        w, h = width // f, height // f
        if aspect is not None:
            _, _, w, h = crop_box(w, h, aspect)
        if w >= tw and h >= th:
            return f
    return 1


def decode_jpeg(data: bytes, target_size=None, aspect: tuple[int, int] | None = CROP_ASPECT, rgb: bool = True) -> np.ndarray:
    """Decode a JPEG to RGB uint8 (H, W, 3), at reduced resolution when that still covers ``target_size``.

    ``target_size`` is the output size the caller will resize to: an int (square) or (width, height); None
    decodes at full size. With ``aspect`` the size check applies to the centre crop of that aspect ratio
    (what the preprocessors take), with None to the whole image. ``rgb=False`` returns OpenCV's BGR (the
    loaders flip channels inside :func:`normalise` instead of converting).
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    flag = cv2.IMREAD_COLOR | _NO_EXIF
    if target_size is not None:
        size = jpeg_size(data)
        if size is not None:
            f = reduction_factor(size[0], size[1], target_size, aspect)
            flag = dict(_REDUCED).get(f, flag)
    try:
        img = cv2.imdecode(buf, flag)
    except cv2.error:  # e.g. more pixels than OPENCV_IO_MAX_IMAGE_PIXELS (metricnet_data/__init__.py)
        img = None
    if img is None:
        raise ValueError(f"not a decodable JPEG ({len(data)} bytes)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if rgb else img


def crop_resize(rgb: np.ndarray, size: int, aspect: tuple[int, int] = CROP_ASPECT) -> np.ndarray:
    """4:3 centre crop, then resize to size x size (uint8, HxWx3)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image HxWx3, got shape {rgb.shape}")
    x0, y0, w, h = crop_box(rgb.shape[1], rgb.shape[0], aspect)
    crop = rgb[y0 : y0 + h, x0 : x0 + w]
    if w == size and h == size:
        return np.ascontiguousarray(crop)
    # bilinear is exact enough (and 5x faster) up to a 2x shrink; beyond that it aliases, so average areas
    interp = cv2.INTER_AREA if (w > 2 * size or h > 2 * size) else cv2.INTER_LINEAR
    return cv2.resize(crop, (size, size), interpolation=interp)


_SCALE = (1.0 / (255.0 * np.asarray(IMAGENET_STD))).astype(np.float32)[:, None, None]
_OFFSET = (-np.asarray(IMAGENET_MEAN) / np.asarray(IMAGENET_STD)).astype(np.float32)[:, None, None]


def normalise(rgb_uint8: np.ndarray, bgr: bool = False) -> torch.Tensor:
    """uint8 HxWx3 RGB (or BGR with ``bgr``) -> float32 CHW RGB tensor, ImageNet normalised: (x/255 - mean)/std."""
    chw = rgb_uint8.transpose(2, 0, 1)
    x = np.ascontiguousarray(chw[::-1] if bgr else chw).astype(np.float32)  # transpose bytes, not floats
    x *= _SCALE
    x += _OFFSET
    return torch.from_numpy(x)


def denormalise(x: torch.Tensor) -> np.ndarray:
    """Inverse of :func:`normalise` (for figures and tests): CHW float -> uint8 HxWx3 RGB."""
    arr = x.detach().cpu().numpy()
    rgb = (arr - _OFFSET) / _SCALE
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8).transpose(1, 2, 0)


def preprocess_metricnet(rgb_uint8: np.ndarray, size: int = METRICNET_SIZE) -> torch.Tensor:
    """MetricNet input: 4:3 centre crop, resize to size x size, ImageNet normalisation -> (3, size, size)."""
    return normalise(crop_resize(rgb_uint8, size))


def preprocess_policy(rgb_uint8: np.ndarray, size: int = POLICY_SIZE) -> torch.Tensor:
    """Policy (NoMaD/FlowNav) frame: the same crop and normalisation at size x size (96) -> (3, size, size)."""
    return normalise(crop_resize(rgb_uint8, size))


def load_frame(data: bytes, size: int) -> torch.Tensor:
    """JPEG bytes -> preprocessed (3, size, size) tensor, decoding at the smallest sufficient resolution.

    Equal to ``preprocess_metricnet(decode_jpeg(data, size), size)`` (channel order handled in one pass)."""
    return normalise(crop_resize(decode_jpeg(data, size, rgb=False), size), bgr=True)


def load_frame_uint8(data: bytes, size: int) -> torch.Tensor:
    """JPEG bytes -> uint8 (3, size, size) RGB tensor: :func:`load_frame` without the normalisation.

    The loaders return these with ``uint8_images=True``: a quarter of the bytes through the worker queues and
    pinned memory, and the float conversion and ImageNet normalisation run on the training device
    (:func:`normalise_on_device`), as NoMaD does. ``normalise_on_device(load_frame_uint8(b, s)[None])[0]`` equals
    ``load_frame(b, s)`` up to float rounding."""
    bgr = crop_resize(decode_jpeg(data, size, rgb=False), size)
    return torch.from_numpy(np.ascontiguousarray(bgr.transpose(2, 0, 1)[::-1]))


_SCALE_T = torch.from_numpy(_SCALE.reshape(1, 3, 1, 1).copy())
_OFFSET_T = torch.from_numpy(_OFFSET.reshape(1, 3, 1, 1).copy())


def normalise_on_device(x: torch.Tensor) -> torch.Tensor:
    """uint8 (B, 3k, S, S) RGB frames (k frames stacked on channels) -> float32 ImageNet-normalised, on x's device."""
    b, c, h, w = x.shape
    if c % 3:
        raise ValueError(f"expected 3*k channels, got {c}")
    y = x.reshape(b, c // 3, 3, h, w).float()
    y = y * _SCALE_T.to(x.device).unsqueeze(1) + _OFFSET_T.to(x.device).unsqueeze(1)
    return y.reshape(b, c, h, w)


IMAGE_KEYS = ("image", "obs", "goal")


def normalise_batch(batch: dict) -> dict:
    """Normalise the uint8 image entries of a collated batch in place (float entries are left as they are)."""
    for k in IMAGE_KEYS:
        v = batch.get(k)
        if torch.is_tensor(v) and v.dtype == torch.uint8:
            batch[k] = normalise_on_device(v)
    return batch
