"""The frozen frame encoder of a feature cache and what its features are a function of.

``FeatureSpec`` records the encoder, its weights, the layer (``lite0.LAYERS``), the input size and the
preprocessing; its ``key`` names the cache folder (``store.feature_cache.cache_key``). ``check_feature_config``
and ``check_input_size`` are the checks of a recipe's (or a checkpoint model section's) ``features`` block.
``FrameEncoder`` (JPEG bytes or RGB frames -> float16 features) is shared by the cache builder
(``training.features``) and the inference handles (``models.io.handles``)."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, replace

import cv2
import numpy as np
import torch

from ...store.feature_cache import cache_key
from ..preprocess import crop_box
from .lite0 import layer_grid, layer_info

FEATURE_VERSION = 1

MAX_INPUT_WIDTH = 1024  # pixels; a feature input is 4:3 with both sides multiples of 32 (FeatureSpec.check)


def check_input_size(size) -> tuple[int, int]:
    """(width, height) of a feature input, or ValueError: two whole numbers, 4:3 (the frames' crop), both multiples
    of 32 (Lite0's padding is fixed for them), at most MAX_INPUT_WIDTH wide. Every frame is resized to it, so a
    crafted size in a checkpoint or a recipe must not reach an allocation."""
    if isinstance(size, (str, bytes)) or not isinstance(size, (list, tuple)) or len(size) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in size):
        raise ValueError(f"feature input size {size!r}: two whole numbers (width, height), e.g. [128, 96]")
    w, h = int(size[0]), int(size[1])
    if w % 32 or h % 32 or w < 32 or h < 32 or w * 3 != h * 4 or w > MAX_INPUT_WIDTH:
        raise ValueError(f"feature input size {w}x{h}: must be 4:3 (the frames' crop), at most {MAX_INPUT_WIDTH} "
                         "wide, with both sides multiples of 32 (Lite0's padding is fixed for them): 128x96, 256x192, ...")
    return w, h


def check_feature_config(f) -> None:
    """A recipe's (or a checkpoint model section's) ``features`` block: ValueError unless its encoder, layer and
    input size are ones the cache can make."""
    if not isinstance(f, dict):
        raise ValueError(f"model.features must be a mapping, got {type(f).__name__}")
    if f.get("encoder", "lite0") != "lite0":
        raise ValueError(f"feature encoder {f.get('encoder')!r}: only lite0 is cached (models.encoders.frame_encoder)")
    layer_info(f.get("layer", "trunk"))
    check_input_size(f.get("input_size", [128, 96]))


MIRROR = "horizontal: the 4:3 crop flipped left-right before the resize"


@dataclass(frozen=True)
class FeatureSpec:
    """What a cached feature is a function of (besides the JPEG bytes)."""

    encoder: str = "lite0"
    weights_sha256: str = ""
    input_size: tuple[int, int] = (128, 96)  # (width, height) the 4:3 centre crop is resized to
    layer: str = "trunk"  # Lite0 stem + MBConv blocks: 320 channels at 1/32; "stride16": 112 at 1/16 (models.encoders.lite0)
    dtype: str = "float16"
    preprocessing: dict = field(default_factory=lambda: {
        "decode": "cv2.imdecode full size, BGR -> RGB, EXIF orientation ignored",
        "crop": "4:3 centre crop (preprocess.crop_box)",
        "resize": "cv2 INTER_AREA when shrinking more than 2x, else INTER_LINEAR; none at equal size",
        "normalise": "(x - 127) / 128 (TensorFlow Lite preprocessing)",
        "batch": "one frame at a time",
    })
    version: int = FEATURE_VERSION

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = [int(v) for v in self.input_size]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        d = dict(d)
        d.pop("key", None)
        size = d.get("input_size", (128, 96))
        d["input_size"] = tuple(size) if isinstance(size, (list, tuple)) else size  # values checked by check()
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    @property
    def key(self) -> str:
        return cache_key(self.to_dict())

    def mirrored(self) -> "FeatureSpec":
        """The spec of the same frames flipped left-right before encoding (the policies' mirror augmentation):
        another cache key, recorded in the preprocessing (absent from plain specs, so their keys do not change)."""
        return replace(self, preprocessing=dict(self.preprocessing, mirror=MIRROR))

    @property
    def is_mirrored(self) -> bool:
        return self.preprocessing.get("mirror") == MIRROR

    @property
    def channels(self) -> int:
        return layer_info(self.layer)[1]

    def grid(self) -> tuple[int, int]:
        """(h, w) of the feature map."""
        return layer_grid(self.input_size, self.layer)

    def check(self) -> "FeatureSpec":
        """Itself, or ValueError saying what is wrong: a known layer and encoder, an input size ``check_input_size``
        accepts (a spec read from a checkpoint sizes the frames every step encodes: a crafted 10^5-pixel side
        would exhaust memory), a sha256 digest, a preprocessing mapping of strings, a float dtype."""
        check_feature_config({"encoder": self.encoder, "layer": self.layer, "input_size": self.input_size})
        if not (isinstance(self.weights_sha256, str) and (self.weights_sha256 == "" or re.fullmatch(
                "[0-9a-f]{64}", self.weights_sha256))):
            raise ValueError(f"feature weights_sha256 {self.weights_sha256!r}: a sha256 hex digest")
        if not isinstance(self.preprocessing, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in self.preprocessing.items()):
            raise ValueError("feature preprocessing: a mapping of names to descriptions")
        if self.dtype not in ("float16", "float32"):
            raise ValueError(f"feature dtype {self.dtype!r}: use float16 or float32")
        return self




class FrameEncoder:
    """The frozen encoder of a FeatureSpec: JPEG bytes or RGB frames -> float16 (C, h, w) features.

    ``layer``: ``trunk`` (320 channels at 1/32), ``stride16`` (112 at 1/16) or ``stage6`` (192 at 1/32), see
    lite0.LAYERS."""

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
        from .lite0 import load_lite0

        layer_info(layer)  # clear errors before the weights load
        self.net, digest = load_lite0(weights)
        self.weights_file = weights
        self.layer = layer
        spec = FeatureSpec(encoder=encoder, weights_sha256=digest, input_size=(w, h), layer=layer)
        self.mirror = bool(mirror)
        self.spec = spec.mirrored() if mirror else spec
        from .runtime import shared_runtime

        # Lite0 in the inference runtime (runtime.py: ONNX Runtime when installed, else torch eager, traced)
        self.runtime = shared_runtime((digest, layer), _Trunk(self.net, layer).eval(), (h, w))

    def _prepare(self, rgb: np.ndarray) -> np.ndarray:
        """RGB uint8 HxWx3 -> uint8 (3, h, w): the 4:3 centre crop (mirrored if the spec says so), resized."""
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image HxWx3, got {getattr(rgb, 'dtype', type(rgb).__name__)} "
                             f"{getattr(rgb, 'shape', '')}")
        x0, y0, w, h = crop_box(rgb.shape[1], rgb.shape[0])
        crop = rgb[y0:y0 + h, x0:x0 + w]
        if self.mirror:
            crop = np.ascontiguousarray(crop[:, ::-1])
        tw, th = self.spec.input_size
        if (w, h) != (tw, th):
            interp = cv2.INTER_AREA if (w > 2 * tw or h > 2 * th) else cv2.INTER_LINEAR
            crop = cv2.resize(crop, (tw, th), interpolation=interp)
        return crop.transpose(2, 0, 1)

    def _encode(self, frames: list[np.ndarray], float32: bool = False) -> np.ndarray:
        """Prepared uint8 (3, h, w) frames -> float16 (n, C, h', w') (``float32``: the runtime's own output, before
        the cast), Lite0's normalisation (x - 127) / 128."""
        from .lite0 import LITE0_MEAN, LITE0_STD

        x = (np.stack(frames).astype(np.float32) - np.float32(LITE0_MEAN)) / np.float32(LITE0_STD)
        y = self.runtime.run(x)
        return y if float32 else y.astype(np.float16)

    def encode_rgbs_float32(self, frames: list[np.ndarray]) -> np.ndarray:
        """RGB uint8 frames -> the runtime's float32 (n, C, h, w) maps, in calls of at most ``batch_frames()``
        frames as ``encode_rgbs``: its output before the cast to float16 (what a ``continuation`` of this
        encoder takes)."""
        out = np.empty((len(frames), self.spec.channels, *self.spec.grid()), dtype=np.float32)
        n = self.batch_frames()
        for i in range(0, len(frames), n):
            out[i:i + n] = self._encode([self._prepare(f) for f in frames[i:i + n]], float32=True)
        return out

    def continuation(self, source: "FrameEncoder") -> "Continuation | None":
        """The rest of the network from ``source``'s layer to this encoder's: ``source``'s float32 maps of frames
        -> this encoder's float16 features of the same frames, bit for bit what ``encode_rgbs`` gives, at the cost
        of the later blocks only (a frame that both encoders see, such as the closed loop's current frame for a
        stride-16 policy and the trunk of MetricNet, runs Lite0's first 11 blocks once). None unless ``source`` is
        the same network (weights, input size, mirroring) cut at an earlier layer and the continuation, run in
        this encoder's runtime, reproduces its output exactly on probe frames (checked once per process)."""
        from .lite0 import layer_info

        if (source.spec.weights_sha256 != self.spec.weights_sha256 or source.spec.input_size != self.spec.input_size
                or source.mirror != self.mirror or source.spec.encoder != self.spec.encoder):
            return None
        first, last = layer_info(source.layer)[0], layer_info(self.layer)[0]
        if first >= last:
            return None
        key = (self.spec.weights_sha256, tuple(self.spec.input_size), source.layer, self.layer,
               self.runtime.name, source.runtime.name)
        if key not in _CONTINUATIONS:
            _CONTINUATIONS[key] = _make_continuation(source, self, first, last)
        return _CONTINUATIONS[key]

    def encode_rgb(self, rgb: np.ndarray) -> torch.Tensor:
        """One RGB uint8 frame -> float16 (C, h, w) (what the closed loop calls)."""
        return torch.from_numpy(self._encode([self._prepare(rgb)])[0])

    def encode_rgbs(self, frames: list[np.ndarray]) -> torch.Tensor:
        """RGB uint8 frames -> float16 (n, C, h, w), in runtime calls of at most ``batch_frames()`` frames (equal
        to ``encode_rgb`` of each within the runtime's tolerance; bit for bit with ONNX Runtime, whose output does
        not depend on the batch). A closed-loop step can bring hundreds of new frames: in one call, ONNX Runtime's
        arena would grow to hold all of their activations (2.3 GB for 768 frames to stride 16 at 128x96, against
        0.5 GB in calls of 32) and keep that size, and the bigger call is slower too."""
        out = np.empty((len(frames), self.spec.channels, *self.spec.grid()), dtype=np.float16)
        n = self.batch_frames()
        for i in range(0, len(frames), n):
            out[i:i + n] = self._encode([self._prepare(f) for f in frames[i:i + n]])
        return torch.from_numpy(out)

    def decode(self, data: bytes) -> np.ndarray:
        """JPEG bytes -> RGB uint8 HxWx3, as the cache's spec says (EXIF orientation ignored); ValueError if it
        does not decode."""
        try:
            img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error:  # more pixels than OPENCV_IO_MAX_IMAGE_PIXELS allows (metricnet_data/__init__.py)
            img = None
        if img is None:
            raise ValueError(f"not a decodable JPEG ({len(data)} bytes)")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def encode_jpeg(self, data: bytes) -> torch.Tensor:
        return self.encode_rgb(self.decode(data))

    def batch_frames(self) -> int:
        """Frames per runtime call in a cache build: 32 at 128x96, fewer for larger inputs (about 1.2 M input
        pixels a call), never depending on the thread count, so a build's batches are the same on any machine."""
        w, h = self.spec.input_size
        return max(1, (32 * 128 * 96) // (w * h))

    def encode_jpegs(self, datas: list[bytes], start: int = 0) -> np.ndarray:
        """JPEG bytes -> float16 (n, C, h, w), in one runtime call; a frame that does not decode raises
        :class:`FrameDecodeError` with ``start`` + its position in ``datas``."""
        frames = []
        for i, data in enumerate(datas):
            try:
                frames.append(self._prepare(self.decode(data)))
            except ValueError as e:
                raise FrameDecodeError(start + i, str(e)) from None
        return self._encode(frames)


_CONTINUATIONS: dict = {}


class Continuation:
    """Lite0's blocks from one cached layer to a later one in an inference runtime (``FrameEncoder.continuation``):
    float32 (n, C, h, w) maps of the earlier layer -> float16 features of the later one."""

    def __init__(self, runtime, channels: int, grid: tuple[int, int], batch: int):
        self.runtime, self.channels, self.grid, self.batch = runtime, int(channels), tuple(grid), max(1, int(batch))

    def run(self, maps: np.ndarray) -> np.ndarray:
        """In calls of at most ``batch`` frames (the runtime's memory follows its biggest call)."""
        out = np.empty((len(maps), self.channels, *self.grid), dtype=np.float16)
        for i in range(0, len(maps), self.batch):
            out[i:i + self.batch] = self.runtime.run(np.ascontiguousarray(maps[i:i + self.batch], dtype=np.float32))
        return out


def _make_continuation(source: FrameEncoder, target: FrameEncoder, first: int, last: int) -> Continuation | None:
    """The continuation's runtime, of the target's kind (ONNX Runtime or OpenVINO; none for the torch fallback,
    whose oneDNN kernels depend on the shapes), kept only if it gives the target's features bit for bit."""
    from .runtime import OnnxRuntime, OpenVinoRuntime, probe_frames

    kinds = {"onnxruntime": OnnxRuntime, "openvino": OpenVinoRuntime}
    if target.runtime.name not in kinds or source.runtime.name not in kinds:
        return None
    w, h = target.spec.input_size
    gh, gw = source.spec.grid()
    example = torch.zeros(1, source.spec.channels, gh, gw)
    try:
        rt = kinds[target.runtime.name](_Blocks(target.net, first, last).eval(), example)
        probe = probe_frames((h, w), 3)
        whole = target.runtime.run(probe)
        split = rt.run(source.runtime.run(probe))
    except Exception:  # noqa: BLE001 - any export or runtime failure: no continuation, each encoder runs whole
        return None
    if whole.shape != split.shape or not np.array_equal(whole, split):
        return None
    return Continuation(rt, target.spec.channels, target.spec.grid(), target.batch_frames())


class FrameDecodeError(ValueError):
    """A frame of a batch that does not decode; ``index`` is its position in the frames given."""

    def __init__(self, index: int, reason: str):
        super().__init__(reason)
        self.index = int(index)


class _Trunk(torch.nn.Module):
    """Lite0 up to a cached layer, as one module (what the runtime exports or traces)."""

    def __init__(self, net: torch.nn.Module, layer: str):
        super().__init__()
        self.net, self.layer = net, layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from .lite0 import lite0_trunk

        return lite0_trunk(self.net, x, self.layer)


class _Blocks(torch.nn.Module):
    """Lite0's MBConv blocks ``first`` to ``last`` - 1 (no stem): one cached layer's maps -> a later layer's."""

    def __init__(self, net: torch.nn.Module, first: int, last: int):
        super().__init__()
        self.net, self.first, self.last = net, int(first), int(last)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        for block in self.net._blocks[self.first:self.last]:
            y = block(y)  # eval mode: no drop-connect, as in lite0_trunk
        return y
