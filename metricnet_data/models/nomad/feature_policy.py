"""NoMaD and FlowNav over cached frozen-encoder features (the CPU recipes' policies).

The paper's NoMaD encodes each context frame with its own EfficientNet and fuses the goal at pixel level (the
current frame and the goal stacked to 6 channels). With a frozen, cached encoder (training/features.py) the
pixels are gone, so the CPU recipes fuse late, at the feature-map level; this is a documented deviation:

* an optional shared stem (``features.head``): ``none`` (default) works on the cached 320-channel trunk maps
  directly; ``train`` puts Lite0's 1x1 head (320 -> 1280, BN, ReLU6; pretrained init) on each map and trains it
  (about 10x the compute of the rest of the model on CPU: 5 maps per sample);
* observation tokens: per context frame, a 1x1 convolution (to ``obs_channels``) keeps the spatial layout
  (where the obstacles are), flattened and projected to ``encoding``;
* goal token: the current and goal maps concatenated on channels (the pixel-level fusion moved to the feature
  map: cell (i, j) of both frames side by side), a 1x1 convolution, GELU (``goal_fusion: 1x1``) or a 1x1 and
  two 3x3 convolutions (``goal_fusion: conv``: a cell compares its neighbourhood in both frames, which is how
  the goal's direction shows), flattened and projected;
* ``layer``: the cached Lite0 layer, ``trunk`` (320 channels at 1/32: 4x3 cells at 128x96) or ``stride16``
  (112 at 1/16: 8x6 cells), see docs/experiments.md for what each gives;
* the rest is NoMaD's: transformer with goal masking, the distance head, the 1-D U-Net and DDPM (NoMaD) or flow
  matching (FlowNav, with no depth token unless depth weights are given).
"""

from __future__ import annotations

import torch
from torch import nn

from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from .flownav import FlowNav
from ..encoders.lite0 import HEAD_CHANNELS, Lite0Head, layer_grid, layer_info
from ..metricnet.model import sinusoidal_table
from .model import NoMaD, PolicyConfig, goal_masked_context


def feature_grid(cfg: PolicyConfig) -> tuple[int, int]:
    f = cfg.features or {}
    return layer_grid(f.get("input_size", (128, 96)), f.get("layer", "trunk"))


class FeatureGoalEncoder(nn.Module):
    """(B, C, 320, h, w) context features + (B, 320, h, w) goal features -> (B, encoding), goal masking."""

    def __init__(self, cfg: PolicyConfig, extra_tokens: int = 0):
        super().__init__()
        self.cfg = cfg
        E = cfg.encoding
        f = dict(cfg.features or {})
        gh, gw = feature_grid(cfg)
        oc, gc = int(f.get("obs_channels", 32)), int(f.get("goal_channels", 64))
        head = f.get("head", "none")
        layer = f.get("layer", "trunk")
        if head not in ("none", "train"):
            raise ValueError(f"features.head must be none or train, got {head!r}")
        if head == "train" and layer != "trunk":
            raise ValueError(f"features.head: train needs features.layer: trunk (Lite0's head reads the trunk), "
                             f"got {layer!r}")
        self.stem = Lite0Head() if head == "train" else nn.Identity()
        ch = HEAD_CHANNELS if head == "train" else layer_info(layer)[1]
        self.obs_reduce = nn.Sequential(nn.Conv2d(ch, oc, 1), nn.GELU())
        self.obs_proj = nn.Linear(oc * gh * gw, E)
        fusion = f.get("goal_fusion", "1x1")
        if fusion == "1x1":
            self.goal_reduce = nn.Sequential(nn.Conv2d(2 * ch, gc, 1), nn.GELU())
        elif fusion == "conv":  # two 3x3 layers after the 1x1: a cell sees its neighbours in both frames
            self.goal_reduce = nn.Sequential(nn.Conv2d(2 * ch, 2 * gc, 1), nn.GELU(),
                                             nn.Conv2d(2 * gc, 2 * gc, 3, padding=1), nn.GELU(),
                                             nn.Conv2d(2 * gc, gc, 3, padding=1), nn.GELU())
        else:
            raise ValueError(f"features.goal_fusion must be 1x1 or conv, got {fusion!r}")
        self.goal_proj = nn.Linear(gc * gh * gw, E)
        self.num_tokens = cfg.context + 1 + extra_tokens
        self.register_buffer("positions", sinusoidal_table(self.num_tokens, E)[None], persistent=False)
        layer = nn.TransformerEncoderLayer(E, cfg.num_heads, cfg.ff_mult * E, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor,
                extra: torch.Tensor | None = None) -> torch.Tensor:
        B, C = obs.shape[:2]
        maps = self.stem(obs.float().flatten(0, 1))  # (B*C, 1280, h, w)
        obs_tok = self.obs_proj(self.obs_reduce(maps).flatten(1)).reshape(B, C, -1)
        current = maps.reshape(B, C, *maps.shape[1:])[:, -1]
        g = self.stem(goal.float())
        goal_tok = self.goal_proj(self.goal_reduce(torch.cat([current, g], dim=1)).flatten(1))[:, None]
        return goal_masked_context(self.transformer, self.positions, obs_tok, goal_tok, goal_mask, extra)


class _FeatureEncoderMixin:
    """Swaps the image encoder of NoMaD / FlowNav for :class:`FeatureGoalEncoder`."""

    def __init__(self, cfg=None, delta_min=NOMAD_DELTA_MIN, delta_max=NOMAD_DELTA_MAX):
        super().__init__(cfg, delta_min, delta_max)
        self.encoder = FeatureGoalEncoder(self.cfg, extra_tokens=self._extra_tokens())

    uses_features = True


class FeatureNoMaD(_FeatureEncoderMixin, NoMaD):
    kind = "nomad"


class FeatureFlowNav(_FeatureEncoderMixin, FlowNav):
    kind = "flownav"
