"""Metric monocular depth for MetricNav: Depth-Anything-V2 (metric head) through transformers, local weights only.

``--weights-depth`` accepts

* a transformers folder (``config.json`` + ``model.safetensors``/``pytorch_model.bin``) of a
  ``DepthAnythingForDepthEstimation`` with ``depth_estimation_type: metric`` (e.g. the
  Depth-Anything-V2-Metric-Indoor-Base-hf release), loaded with ``local_files_only``;
* a single ``.safetensors`` / ``.pt`` / ``.pth`` state dict in transformers' key names, paired with the default
  ViT-B metric-indoor configuration (max depth 20 m). Loading is strict: a file with other keys is refused with the
  list of mismatching keys.

The network predicts depth per pixel; we treat it as z-depth (what it was trained on with pinhole images) and
back-project it through the episode's real camera model (``Camera.unproject(kind="z")``), fisheye included.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..models.weights import WeightsError, sha256_of

SUGGESTED_WEIGHTS = "Depth-Anything-V2-Metric-Indoor-Base-hf"  # the paper's ViT-B with the metric indoor head

NO_WEIGHTS = (
    "MetricNav and NaviDiffusor take their metric depth from Depth-Anything-V2 (the paper's method, the default "
    "--depth-source model), which needs --weights-depth PATH: a local transformers folder such as "
    f"{SUGGESTED_WEIGHTS}/ (config.json + model.safetensors) or a state-dict file of it; no model hub is "
    "contacted. Or pass --depth-source sim for the ablation with the simulator's true depth (its columns say "
    "'sim depth')."
)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def default_metric_config(max_depth: float = 20.0):
    """Depth-Anything-V2 ViT-B with the metric (indoor) head."""
    from transformers import DepthAnythingConfig, Dinov2Config

    backbone = Dinov2Config(
        hidden_size=768, num_hidden_layers=12, num_attention_heads=12, patch_size=14, image_size=518,
        out_features=["stage3", "stage6", "stage9", "stage12"], out_indices=[3, 6, 9, 12],
        reshape_hidden_states=False, apply_layernorm=True,
    )
    return DepthAnythingConfig(
        backbone_config=backbone, fusion_hidden_size=128, neck_hidden_sizes=[96, 192, 384, 768],
        head_hidden_size=32, reassemble_hidden_size=768, depth_estimation_type="metric", max_depth=int(round(max_depth)),
    )


def _read_state(path: Path) -> dict:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: not a state dict; pass a transformers Depth-Anything-V2 metric folder or file")
    return state


class DepthModel:
    """``predict(rgb uint8 (H, W, 3), camera) -> range depth (H, W) float32`` in metres."""

    def __init__(self, weights: str | Path | None, input_size: int = 518, max_depth: float = 20.0):
        if not weights:
            raise FileNotFoundError(NO_WEIGHTS)
        from transformers import DepthAnythingForDepthEstimation

        p = Path(weights)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such depth weights file or folder (--weights-depth)")
        if p.is_dir():
            try:
                self.net = DepthAnythingForDepthEstimation.from_pretrained(str(p), local_files_only=True)
            except Exception as e:  # noqa: BLE001 - turned into a clear user error
                raise WeightsError(f"{p}: cannot load a DepthAnythingForDepthEstimation folder ({e})") from e
            files = sorted(p.glob("*.safetensors")) + sorted(p.glob("*.bin"))
            self.sha256 = sha256_of(files[0]) if files else ""
        else:
            state = _read_state(p)
            if not any(k.startswith("backbone.") for k in state) or not any(k.startswith("head.") for k in state):
                raise WeightsError(
                    f"{p}: not a transformers DepthAnythingForDepthEstimation state dict (no backbone.* / head.* "
                    f"keys, e.g. {sorted(state)[:3]}); pass the transformers folder of the Depth-Anything-V2 metric "
                    f"release (config.json + model.safetensors)"
                )
            self.net = DepthAnythingForDepthEstimation(default_metric_config(max_depth))
            missing, unexpected = self.net.load_state_dict(state, strict=False)
            if missing or unexpected:
                raise WeightsError(
                    f"{p}: not a transformers Depth-Anything-V2 metric ViT-B state dict "
                    f"(missing {len(missing)} keys e.g. {list(missing)[:3]}, unexpected {len(unexpected)} e.g. "
                    f"{list(unexpected)[:3]}); pass the transformers folder of the metric release"
                )
            self.sha256 = sha256_of(p)
        cfg = self.net.config
        if getattr(cfg, "depth_estimation_type", "relative") != "metric":
            raise WeightsError(f"{p}: a relative-depth Depth-Anything model; MetricNav needs the metric head")
        self.net.eval()
        patch = int(getattr(cfg.backbone_config, "patch_size", 14))
        self.input_size = max(patch, (int(input_size) // patch) * patch)
        self.patch = patch

    @torch.no_grad()
    def predict(self, rgb: np.ndarray, camera=None) -> np.ndarray:
        import cv2

        h, w = rgb.shape[:2]
        s = self.input_size
        img = cv2.resize(rgb, (s, s), interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
        x = torch.from_numpy(((img - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))[None]
        out = self.net(pixel_values=x).predicted_depth  # (1, s, s)
        z = torch.nn.functional.interpolate(out[:, None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
        z = z.numpy().astype(np.float64)
        if camera is None:
            return z.astype(np.float32)
        # z-depth -> range along each ray of the real camera model
        d, valid = camera.rays()
        with np.errstate(divide="ignore", invalid="ignore"):
            rng = np.where(valid & (d[..., 2] > 1e-6), z / d[..., 2], 0.0)
        return rng.astype(np.float32)
