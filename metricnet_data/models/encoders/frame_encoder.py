"""The frozen frame encoder of a feature cache (``FrameEncoder``: JPEG bytes or RGB frames -> float16 trunk
features), shared by the cache builder (``training.features``) and the inference handles (``models.io.handles``)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ...store.feature_cache import FeatureSpec, check_feature_config, check_input_size
from ..preprocess import crop_box


class FrameEncoder:
    """The frozen encoder of a FeatureSpec: JPEG bytes or RGB frames -> float16 (C, h, w) features.

    ``layer``: ``trunk`` (320 channels at 1/32), ``stride16`` (112 at 1/16) or ``stage6`` (192 at 1/32), see
    store.feature_cache.LAYERS."""

    @classmethod
    def from_config(cls, f: dict) -> "FrameEncoder":
        """The encoder a recipe's ``model.features`` block names."""
        check_feature_config(f)
        return cls(f.get("encoder", "lite0"), tuple(f.get("input_size", (128, 96))), f.get("weights"),
                   f.get("layer", "trunk"))

    @classmethod
    def for_spec(cls, spec: FeatureSpec, weights: str | None = None) -> "FrameEncoder":
        """The encoder that makes ``spec``'s features (mirrored or not)."""
        return cls(spec.encoder, tuple(spec.input_size), weights, spec.layer, spec.is_mirrored)

    def __init__(self, encoder: str = "lite0", input_size: tuple[int, int] = (128, 96), weights: str | None = None,
                 layer: str = "trunk", mirror: bool = False):
        if encoder != "lite0":
            raise ValueError(f"feature encoder {encoder!r}: only 'lite0' (EfficientNet-Lite0, installed with the "
                             "package) can be cached")
        w, h = check_input_size(input_size)
        from .lite0 import layer_info, load_lite0

        layer_info(layer)  # clear errors before the weights load
        self.net, digest = load_lite0(weights)
        self.weights_file = weights
        self.layer = layer
        spec = FeatureSpec(encoder=encoder, weights_sha256=digest, input_size=(w, h), layer=layer)
        self.mirror = bool(mirror)
        self.spec = spec.mirrored() if mirror else spec
        from ..tracing import TracedPerSignature

        self._trunk = TracedPerSignature(_Trunk(self.net, layer).eval())  # the same bits as eager, 1.5x faster a frame

    def _prepare(self, rgb: np.ndarray) -> torch.Tensor:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image HxWx3, got {rgb.dtype} {rgb.shape}")
        x0, y0, w, h = crop_box(rgb.shape[1], rgb.shape[0])
        crop = rgb[y0:y0 + h, x0:x0 + w]
        if self.mirror:
            crop = np.ascontiguousarray(crop[:, ::-1])
        tw, th = self.spec.input_size
        if (w, h) != (tw, th):
            interp = cv2.INTER_AREA if (w > 2 * tw or h > 2 * th) else cv2.INTER_LINEAR
            crop = cv2.resize(crop, (tw, th), interpolation=interp)
        from .lite0 import normalise_lite0

        return normalise_lite0(torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1)))[None])

    @torch.no_grad()
    def encode_rgb(self, rgb: np.ndarray) -> torch.Tensor:
        """One RGB uint8 frame -> float16 (C, h, w) (what the closed loop calls)."""
        x = self._prepare(rgb)
        threads = torch.get_num_threads()
        if threads == 1:
            return self._trunk(x)[0].to(torch.float16)
        # always on one intra-op thread: the kernels (and so the bits) depend on the thread count
        torch.set_num_threads(1)
        try:
            return self._trunk(x)[0].to(torch.float16)
        finally:
            torch.set_num_threads(threads)

    def encode_jpeg(self, data: bytes) -> torch.Tensor:
        try:
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error:  # more pixels than OPENCV_IO_MAX_IMAGE_PIXELS allows (metricnet_data/__init__.py)
            img = None
        if img is None:
            raise ValueError(f"not a decodable JPEG ({len(data)} bytes)")
        return self.encode_rgb(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


class _Trunk(torch.nn.Module):
    """Lite0 up to a cached layer, as one module (what ``TracedPerSignature`` traces)."""

    def __init__(self, net: torch.nn.Module, layer: str):
        super().__init__()
        self.net, self.layer = net, layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from .lite0 import lite0_trunk

        return lite0_trunk(self.net, x, self.layer)
