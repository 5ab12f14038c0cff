"""The released MetricNet architecture (utn-air/metricnet) under the original's parameter names: convolutional
residual projection of the image features, residual MLP blocks with BatchNorm on the depth tokens, tanh-GELU.
``released.py`` maps the authors' ``latest.pth`` onto it and writes run folders."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from ..encoders.backbones import DepthEncoderConfig, build_dinov2, dinov2_patch_tokens

RELEASED_METRICNET = "metricnet-release-v1"  # meta["architecture"] of an imported MetricNet


@dataclass
class ReleasedMetricNetConfig:
    """The released MetricNet (metricnet/config/metricnet.yaml); the names are its own where it has them."""

    image_size: int = 224
    horizon: int = 8
    d_model: int = 384
    n_conv_res_blocks: int = 1
    n_lin_res_blocks: int = 3
    num_layers: int = 3
    num_heads: int = 6
    dropout: float = 0.1
    max_tokens: int = 307
    loss_lambda: float = 1.0  # the original: plain MSE in mm^2
    depth: DepthEncoderConfig = field(default_factory=lambda: DepthEncoderConfig(frozen=False))

    @classmethod
    def from_dict(cls, d: dict | None) -> "ReleasedMetricNetConfig":
        d = dict(d or {})
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown released-MetricNet settings {unknown}")
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d and k != "depth"}
        return cls(**known, depth=DepthEncoderConfig.from_dict(d.get("depth") or {"frozen": False}))

    def to_dict(self) -> dict:
        return asdict(self)


def _gelu() -> nn.Module:
    return nn.GELU(approximate="tanh")


class _TokenBN(nn.Module):
    """BatchNorm1d over the channel axis of (B, T, C) tokens."""

    def __init__(self, d: int):
        super().__init__()
        self.bn = nn.BatchNorm1d(d)

    def forward(self, x):
        return self.bn(x.transpose(1, 2)).transpose(1, 2)


class _ConvTokens(nn.Module):
    """1x1 conv to D, depthwise k x k, squeeze-excite, 1x1 conv, residual; then tokens (B, h*w, D) with BN."""

    def __init__(self, d_in: int, d: int, k: int = 5):
        super().__init__()
        self.in1, self.in1_bn = nn.Conv2d(d_in, d, 1, bias=False), nn.BatchNorm2d(d)
        self.dw, self.dw_bn = nn.Conv2d(d, d, k, padding=k // 2, groups=d, bias=False), nn.BatchNorm2d(d)
        self.act = _gelu()
        hidden = max(4, d // 4)
        self.se = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(d, hidden, 1), _gelu(), nn.Conv2d(hidden, d, 1),
                                nn.Sigmoid())
        self.out1, self.out1_bn = nn.Conv2d(d, d, 1, bias=False), nn.BatchNorm2d(d)
        self.post_bn_tokens = _TokenBN(d)

    def forward(self, x):
        y = self.act(self.in1_bn(self.in1(x)))
        h = self.act(self.dw_bn(self.dw(y)))
        y = self.act(y + self.out1_bn(self.out1(h * self.se(h))))
        return self.post_bn_tokens(y.flatten(2).transpose(1, 2))


class _MLPTokens(nn.Module):
    """x + drop(Linear-BN-GELU(Linear-BN-GELU(x))), then GELU; no biases before the BatchNorms."""

    def __init__(self, d: int, expansion: int = 4, drop: float = 0.1):
        super().__init__()
        h = d * expansion
        self.in1 = nn.Sequential(nn.Linear(d, h, bias=False), _TokenBN(h), _gelu())
        self.in2 = nn.Sequential(nn.Linear(h, d, bias=False), _TokenBN(d), _gelu())
        self.drop = nn.Dropout(drop)
        self.act = _gelu()

    def forward(self, x):
        return self.act(x + self.drop(self.in2(self.in1(x))))


class ReleasedMetricNet(nn.Module):
    """MetricNet as utn-air/metricnet builds it, with the interface of our ``MetricNet`` (phi in millimetres).

    Tokens [CLS, 7x7 EfficientNet-B0 tokens, 16x16 DINOv2 tokens, waypoint token] at 224 px, fixed sinusoidal
    positions, a 3-layer post-norm transformer (6 heads, feed-forward 4D, dropout 0.1), LayerNorm-MLP head on CLS.
    """

    kind = "scalenet"

    def __init__(self, cfg: ReleasedMetricNetConfig | dict | None = None):
        super().__init__()
        from efficientnet_pytorch import EfficientNet

        from .model import sinusoidal_table

        cfg = cfg if isinstance(cfg, ReleasedMetricNetConfig) else ReleasedMetricNetConfig.from_dict(cfg)
        self.cfg = cfg
        D = cfg.d_model
        self.depth_encoder = build_dinov2(cfg.depth)
        self.depth_project = nn.Sequential(*[_MLPTokens(cfg.depth.hidden_size) for _ in range(cfg.n_lin_res_blocks)])
        flat = 128 * math.ceil(math.ceil(cfg.horizon / 2) / 2)
        self.waypoint_encoder = nn.Sequential(
            nn.Conv1d(2, 64, 3, stride=2, padding=1), nn.BatchNorm1d(64), _gelu(),
            nn.Conv1d(64, 128, 3, stride=2, padding=1), nn.BatchNorm1d(128), _gelu(),
            nn.Flatten(), nn.Linear(flat, D), nn.BatchNorm1d(D), _gelu(),
        )
        self.image_encoder = EfficientNet.from_name("efficientnet-b0", in_channels=3, num_classes=D,
                                                    image_size=cfg.image_size)
        self.image_encoder.set_swish(memory_efficient=False)
        self.img_proj = nn.Sequential(*[_ConvTokens(1280 if i == 0 else D, D) for i in range(cfg.n_conv_res_blocks)])
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        layer = nn.TransformerEncoderLayer(D, cfg.num_heads, 4 * D, cfg.dropout, activation="gelu", batch_first=True)
        self.transformer_encoder = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.positional_encoding = nn.Module()
        self.positional_encoding.register_buffer("pos_enc", sinusoidal_table(cfg.max_tokens, D)[None])
        self.scale_pred_net = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, 128), _gelu(), nn.Linear(128, 64), _gelu(),
                                            nn.Linear(64, 1))

    def frame_tokens(self, images: torch.Tensor) -> torch.Tensor:
        img = self.img_proj(self.image_encoder.extract_features(images))
        depth = self.depth_project(dinov2_patch_tokens(self.depth_encoder, images))
        return torch.cat([img, depth], dim=1)

    def forward_tokens(self, frame_tokens: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        B = waypoints.shape[0]
        if frame_tokens.shape[0] != B:
            frame_tokens = frame_tokens.expand(B, -1, -1)
        wp = self.waypoint_encoder(waypoints.transpose(1, 2))[:, None]
        seq = torch.cat([self.cls_token.expand(B, -1, -1), frame_tokens, wp], dim=1)
        if seq.shape[1] > self.positional_encoding.pos_enc.shape[1]:
            raise ValueError(f"{seq.shape[1]} tokens, positions for {self.positional_encoding.pos_enc.shape[1]}: "
                             f"frames must be {self.cfg.image_size} px")
        seq = seq + self.positional_encoding.pos_enc[:, : seq.shape[1]].to(seq.dtype)
        return self.scale_pred_net(self.transformer_encoder(seq)[:, 0]).squeeze(-1)

    def forward(self, images: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        """phi in millimetres (B,); images ImageNet-normalised (B or 1, 3, 224, 224); waypoints (B, H, 2), mean step 1."""
        return self.forward_tokens(self.frame_tokens(images), waypoints)

    def loss(self, phi_pred_mm: torch.Tensor, phi_gt_m: torch.Tensor) -> torch.Tensor:
        return self.cfg.loss_lambda * torch.mean((phi_pred_mm.float() - phi_gt_m.float() * 1000.0) ** 2)
