"""Metric monocular depth for MetricNav: Depth-Anything-V2 (metric head) through transformers, local weights only.

``--weights-depth`` accepts

* the original metric checkpoint as released by Depth-Anything-V2, e.g. ``depth_anything_v2_metric_hypersim_vitb.pth``
  (Indoor-Base, what the paper's code uses): keys ``pretrained.*`` / ``depth_head.*``, mapped onto transformers'
  ``DepthAnythingForDepthEstimation`` (encoder size read from the file; max depth 20 m, 80 m when the name says
  ``vkitti``), strictly: every key must be used and every model parameter filled;
* a transformers folder (``config.json`` + ``model.safetensors``) of a ``DepthAnythingForDepthEstimation`` with
  ``depth_estimation_type: metric`` (e.g. ``Depth-Anything-V2-Metric-Indoor-Base-hf``), ``local_files_only``;
* a single ``.safetensors`` / ``.pth`` state dict in transformers' key names (``backbone.*``, ``neck.*``,
  ``head.*``), paired with the ViT-B metric-indoor configuration (max depth 20 m), strictly.

Whatever the source, the built network must really have the metric head (Sigmoid x max_depth): transformers
4.40-4.44 accept a metric config yet build the relative ReLU head, which is refused here.

Preprocessing is the original's: RGB / 255, resized keeping the aspect ratio so that the shorter side is 518 and both
sides are multiples of 14 (bicubic), ImageNet normalisation; the prediction is resized back bilinearly
(``align_corners=True``). Position embeddings are interpolated as the original DINOv2 does.

The network predicts depth per pixel; we treat it as z-depth (what it was trained on with pinhole images) and
convert it to range along each ray of the episode's real camera model (fisheye included).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import torch

from ..io.weights import WeightsError, load_strict, map_depth_anything_keys, sha256_of, to_naming_of

SUGGESTED_WEIGHTS = "depth_anything_v2_metric_hypersim_vitb.pth"  # the paper's ViT-B with the metric indoor head

NO_WEIGHTS = (
    "MetricNav and NaviDiffusor take their metric depth from Depth-Anything-V2 (the paper's method, the default "
    "--depth-source model), which needs --weights-depth PATH: the original checkpoint "
    f"{SUGGESTED_WEIGHTS} or a transformers folder such as Depth-Anything-V2-Metric-Indoor-Base-hf/; no model hub is "
    "contacted. Or pass --depth-source sim for the ablation with the simulator's true depth (its columns say "
    "'sim depth')."
)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float64)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float64)

# Depth-Anything-V2's decoder sizes per encoder width (metric_depth/run.py model_configs) and the blocks whose
# outputs feed it (intermediate_layer_idx, 0-based; transformers' out_indices are these + 1).
DAV2_SIZES = {
    384: {"encoder": "vits", "heads": 6, "features": 64, "out_channels": [48, 96, 192, 384], "layers": [2, 5, 8, 11]},
    768: {"encoder": "vitb", "heads": 12, "features": 128, "out_channels": [96, 192, 384, 768],
          "layers": [2, 5, 8, 11]},
    1024: {"encoder": "vitl", "heads": 16, "features": 256, "out_channels": [256, 512, 1024, 1024],
           "layers": [4, 11, 17, 23]},
}


def metric_config(embed_dim: int = 768, depth: int = 12, max_depth: float = 20.0):
    """DepthAnythingConfig of a Depth-Anything-V2 metric model (ViT-B, indoor by default)."""
    from transformers import DepthAnythingConfig, Dinov2Config

    if embed_dim not in DAV2_SIZES:
        raise ValueError(f"no Depth-Anything-V2 model has a {embed_dim}-wide encoder (384, 768 or 1024)")
    size = DAV2_SIZES[embed_dim]
    idx = [i + 1 for i in size["layers"]]
    backbone = Dinov2Config(
        hidden_size=embed_dim, num_hidden_layers=depth, num_attention_heads=size["heads"], patch_size=14,
        image_size=518, out_features=[f"stage{i}" for i in idx], out_indices=idx,
        reshape_hidden_states=False, apply_layernorm=True,
    )
    return DepthAnythingConfig(
        backbone_config=backbone, patch_size=14, fusion_hidden_size=size["features"],
        neck_hidden_sizes=size["out_channels"], head_hidden_size=32, reassemble_hidden_size=embed_dim,
        depth_estimation_type="metric", max_depth=int(round(max_depth)),  # transformers types it int
    )


def default_metric_config(max_depth: float = 20.0):
    """Depth-Anything-V2 ViT-B with the metric (indoor) head."""
    return metric_config(768, 12, max_depth)


def input_size_for(height: int, width: int, target: int = 518, multiple: int = 14) -> tuple[int, int]:
    """(height, width) the original feeds the network: aspect kept, shorter side ``target``, multiples of 14.

    As Depth-Anything-V2's ``Resize(keep_aspect_ratio=True, resize_method="lower_bound", ensure_multiple_of=14)``:
    scale so both sides reach at least ``target``, round each side to the nearest multiple (half to even), and take
    the next multiple up when rounding fell below ``target``.
    """
    scale = max(target / height, target / width)

    def fit(x: float) -> int:
        y = int(np.round(x / multiple) * multiple)
        if y < target:
            y = int(math.ceil(x / multiple) * multiple)
        return y

    return fit(scale * height), fit(scale * width)


def preprocess(rgb: np.ndarray, target: int = 518, multiple: int = 14) -> torch.Tensor:
    """uint8 RGB (H, W, 3) -> (1, 3, h, w) float32 network input, as the original ``image2tensor``."""
    import cv2

    h, w = rgb.shape[:2]
    nh, nw = input_size_for(h, w, target, multiple)
    img = rgb.astype(np.float64) / 255.0
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_CUBIC)
    img = (img - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32))[None]


def check_metric_head(net, path) -> float:
    """The head's max depth, or a WeightsError unless ``net`` really ends in Sigmoid x max_depth."""
    import transformers

    cfg = net.config
    head = getattr(net, "head", None)
    act = getattr(head, "activation2", None)
    max_depth = getattr(head, "max_depth", None)
    fix = (f"MetricNav needs the metric head; transformers {transformers.__version__} is installed and metric "
           "Depth-Anything needs transformers>=4.45 (pip install -U 'transformers>=4.45')")
    if getattr(cfg, "depth_estimation_type", "relative") != "metric":
        raise WeightsError(f"{path}: a relative-depth Depth-Anything model (depth_estimation_type "
                           f"{getattr(cfg, 'depth_estimation_type', None)!r}); MetricNav needs a metric checkpoint, "
                           "e.g. depth_anything_v2_metric_hypersim_vitb.pth")
    if not isinstance(act, torch.nn.Sigmoid):
        raise WeightsError(f"{path}: the model was built with a {type(act).__name__} output, not the metric "
                           f"Sigmoid x max_depth head; {fix}")
    if max_depth is None or not float(max_depth) > 1.0 or abs(float(max_depth) - float(cfg.max_depth)) > 1e-6:
        raise WeightsError(f"{path}: the depth head scales by {max_depth!r}, not the metric max_depth "
                           f"{getattr(cfg, 'max_depth', None)!r}; {fix}")
    return float(max_depth)


def _read_state(path: Path) -> dict:
    from ...core.untrusted import UntrustedInputError, safetensors_load, torch_load

    try:
        if path.suffix == ".safetensors":
            return safetensors_load(path)
        state = torch_load(path, what="PyTorch state dict")
    except UntrustedInputError as e:
        raise WeightsError(f"{e}; pass the original .pth or a transformers folder") from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{path}: not a state dict; pass a Depth-Anything-V2 metric .pth or transformers folder")
    return state


def _summary(names) -> str:
    return ", ".join(names[:5]) + (f" ... (+{len(names) - 5} more)" if len(names) > 5 else "")


def _original_max_depth(path: Path) -> float:
    return 80.0 if re.search("vkitti", path.name, re.IGNORECASE) else 20.0


def build_from_original(state: dict, path: Path, max_depth: float | None = None):
    """A DepthAnythingForDepthEstimation filled strictly from an original Depth-Anything-V2 metric state dict."""
    from transformers import DepthAnythingForDepthEstimation

    if "pretrained.cls_token" not in state or not any(k.startswith("depth_head.") for k in state):
        raise WeightsError(f"{path}: an original Depth-Anything-V2 file needs both the encoder (pretrained.*) and "
                           "the depth head (depth_head.*); pass the whole metric checkpoint")
    dim = int(state["pretrained.cls_token"].shape[-1])
    blocks = {int(m.group(1)) for k in state if (m := re.match(r"pretrained\.blocks\.(\d+)\.", k))}
    if dim not in DAV2_SIZES or not blocks:
        raise WeightsError(f"{path}: a {dim}-wide encoder with {len(blocks)} blocks is no Depth-Anything-V2 model")
    md = _original_max_depth(path) if max_depth is None else float(max_depth)
    from .backbones import use_depth_anything_positions

    with torch.device("meta"):  # every parameter comes from the file: skip the random initialisation
        net = DepthAnythingForDepthEstimation(metric_config(dim, max(blocks) + 1, md))
    mapped = to_naming_of(map_depth_anything_keys(state, path, with_head=True), net.state_dict().keys())
    load_strict(net, mapped, path, f"Depth-Anything-V2 metric {DAV2_SIZES[dim]['encoder']} model", assign=True)
    leftover = [n for n, t in list(net.named_parameters()) + list(net.named_buffers()) if t.is_meta]
    if leftover:
        raise WeightsError(f"{path}: the file left {_summary(leftover)} unset")
    return use_depth_anything_positions(net)


class DepthModel:
    """``predict(rgb uint8 (H, W, 3), camera) -> range depth (H, W) float32`` in metres."""

    def __init__(self, weights: str | Path | None, input_size: int = 518, max_depth: float | None = None):
        if not weights:
            raise FileNotFoundError(NO_WEIGHTS)
        from transformers import DepthAnythingForDepthEstimation

        from .backbones import use_depth_anything_positions

        p = Path(weights)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such depth weights file or folder (--weights-depth)")
        if p.is_dir():
            try:
                net = DepthAnythingForDepthEstimation.from_pretrained(str(p), local_files_only=True)
            except Exception as e:  # noqa: BLE001 - turned into a clear user error
                raise WeightsError(f"{p}: cannot load a DepthAnythingForDepthEstimation folder ({e})") from e
            files = sorted(p.glob("*.safetensors")) + sorted(p.glob("*.bin"))
            self.sha256 = sha256_of(files[0]) if files else ""
        else:
            state = _read_state(p)
            if any(k.startswith("pretrained.") for k in state):
                net = build_from_original(state, p, max_depth)
            elif any(k.startswith("backbone.") for k in state) and any(k.startswith("head.") for k in state):
                net = DepthAnythingForDepthEstimation(default_metric_config(20.0 if max_depth is None else max_depth))
                load_strict(net, to_naming_of(state, net.state_dict().keys()), p,
                            "transformers Depth-Anything-V2 metric ViT-B (DepthAnythingForDepthEstimation)")
            else:
                raise WeightsError(
                    f"{p}: neither an original Depth-Anything-V2 checkpoint (pretrained.* / depth_head.*) nor a "
                    f"transformers DepthAnythingForDepthEstimation state dict (backbone.* / head.*); keys e.g. "
                    f"{sorted(state)[:3]}; pass depth_anything_v2_metric_hypersim_vitb.pth"
                )
            self.sha256 = sha256_of(p)
        self.max_depth = check_metric_head(net, p)
        self.net = use_depth_anything_positions(net).eval()
        patch = int(getattr(net.config, "patch_size", 14))
        self.input_size = max(patch, (int(input_size) // patch) * patch)
        self.patch = patch

    @torch.no_grad()
    def predict(self, rgb: np.ndarray, camera=None) -> np.ndarray:
        h, w = rgb.shape[:2]
        x = preprocess(rgb, self.input_size, self.patch)
        out = self.net(pixel_values=x).predicted_depth  # (1, h', w')
        z = torch.nn.functional.interpolate(out[:, None], size=(h, w), mode="bilinear", align_corners=True)[0, 0]
        z = z.numpy().astype(np.float64)
        if camera is None:
            return z.astype(np.float32)
        # z-depth -> range along each ray of the real camera model
        d, valid = camera.rays()
        with np.errstate(divide="ignore", invalid="ignore"):
            rng = np.where(valid & (d[..., 2] > 1e-6), z / d[..., 2], 0.0)
        return rng.astype(np.float32)
