"""Image and depth backbones built from configuration only (no network access).

* EfficientNet-B0 from ``efficientnet-pytorch`` (``EfficientNet.from_name``). The paper recipes use the exact
  B0; the CPU recipes shrink it with the library's own ``width_coefficient`` / ``depth_coefficient`` knobs.
* The DINOv2 ViT-S/14 encoder of Depth-Anything-V2 as transformers' ``Dinov2Model`` (built from a
  ``Dinov2Config``). The CPU recipes use a tiny ViT (fewer layers, smaller width and patch).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

# ImageNet statistics used by both encoders' preprocessing.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EfficientNetConfig:
    """``efficientnet-b0`` exactly when both coefficients are None (the paper)."""

    name: str = "efficientnet-b0"
    width_coefficient: float | None = None
    depth_coefficient: float | None = None

    @classmethod
    def from_dict(cls, d: dict | None) -> "EfficientNetConfig":
        d = dict(d or {})
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def to_dict(self) -> dict:
        return asdict(self)


def build_efficientnet(cfg: EfficientNetConfig, image_size: int, in_channels: int = 3) -> nn.Module:
    """An EfficientNet whose ``extract_features`` gives (B, F, h, w); classifier kept so ImageNet files load strictly."""
    from efficientnet_pytorch import EfficientNet

    over: dict = {"image_size": int(image_size)}
    if cfg.width_coefficient is not None:
        over["width_coefficient"] = float(cfg.width_coefficient)
    if cfg.depth_coefficient is not None:
        over["depth_coefficient"] = float(cfg.depth_coefficient)
    net = EfficientNet.from_name(cfg.name, in_channels=in_channels, **over)
    # The memory-efficient swish is a custom autograd function that torch.compile cannot trace; the plain one is
    # numerically identical.
    net.set_swish(memory_efficient=False)
    return net


def efficientnet_feature_dim(net: nn.Module) -> int:
    return int(net._conv_head.out_channels)


def efficientnet_feature_grid(image_size: int) -> int:
    """Spatial size of ``extract_features`` at a square input: five stride-2 stages (224 -> 7)."""
    s = int(image_size)
    for _ in range(5):
        s = (s + 1) // 2  # 'same' padding: ceil(s / 2)
    return s


def _groups_for(channels: int, divisor: int = 16) -> int:
    """NoMaD's rule (channels // 16 groups), made valid for every width: the largest divisor <= that."""
    g = max(1, channels // divisor)
    while channels % g:
        g -= 1
    return g


def replace_batchnorm_with_groupnorm(module: nn.Module, divisor: int = 16, eps: float | None = None) -> nn.Module:
    """Swap every BatchNorm2d for a GroupNorm with the same affine parameters (in place; returns the module).

    ``eps`` None keeps the BatchNorm's eps (1e-3 in efficientnet-pytorch); NoMaD's own replacement builds its
    GroupNorms with torch's default 1e-5.
    """
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d):
            gn = nn.GroupNorm(_groups_for(child.num_features, divisor), child.num_features,
                              eps=child.eps if eps is None else float(eps))
            with torch.no_grad():
                if child.affine:
                    gn.weight.copy_(child.weight)
                    gn.bias.copy_(child.bias)
            setattr(module, name, gn)
        else:
            replace_batchnorm_with_groupnorm(child, divisor, eps)
    return module


@dataclass
class DepthEncoderConfig:
    """The DINOv2 encoder of Depth-Anything-V2 (ViT-S/14 by default: the paper)."""

    hidden_size: int = 384
    num_hidden_layers: int = 12
    num_attention_heads: int = 6
    patch_size: int = 14
    pretrain_image_size: int = 518  # sets the stored position-embedding grid (37 x 37 for the real weights)
    mlp_ratio: int = 4
    frozen: bool = True
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict | None) -> "DepthEncoderConfig":
        d = dict(d or {})
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def to_dict(self) -> dict:
        return asdict(self)


def build_dinov2(cfg: DepthEncoderConfig) -> nn.Module:
    from transformers import Dinov2Config, Dinov2Model

    conf = Dinov2Config(
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        patch_size=cfg.patch_size,
        image_size=cfg.pretrain_image_size,
        mlp_ratio=cfg.mlp_ratio,
        layerscale_value=1.0,
        **cfg.extra,
    )
    return Dinov2Model(conf)


def dinov2_patch_tokens(model: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """Patch tokens (B, (S/p)^2, C) of the last block after the final LayerNorm, class token dropped."""
    out = model(pixel_values=images)
    return out.last_hidden_state[:, 1:, :]


def set_frozen(module: nn.Module, frozen: bool) -> None:
    for p in module.parameters():
        p.requires_grad_(not frozen)
