"""Image and depth backbones built from configuration only (no network access).

* EfficientNet-B0 from ``efficientnet-pytorch`` (``EfficientNet.from_name``). The paper recipes use the exact
  B0; the CPU recipes shrink it with the library's own ``width_coefficient`` / ``depth_coefficient`` knobs.
* The DINOv2 ViT-S/14 encoder of Depth-Anything-V2 as transformers' ``Dinov2Model`` (built from a
  ``Dinov2Config``). The CPU recipes use a tiny ViT (fewer layers, smaller width and patch). Its position
  embeddings are resized the way Depth-Anything-V2's own DINOv2 does (:func:`use_depth_anything_positions`), so
  the frozen tokens equal the original's at every input size, not only at 518 x 518.
"""

from __future__ import annotations

import math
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
    allow_random_frozen: bool = False  # training refuses a frozen encoder without weights unless this is set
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
    return use_depth_anything_positions(Dinov2Model(conf))


# Depth-Anything-V2's DINOv2 resizes its stored position-embedding grid (37 x 37 at 518 px) with
# ``scale_factor = (n + 0.1) / 37`` (its ``interpolate_offset``), bicubic, no antialias, in float32; transformers
# asks for ``size = n`` instead, which samples the grid at slightly different places. We swap the embeddings'
# class for a subclass with the original rule (same parameters and state-dict keys).
DAV2_INTERPOLATE_OFFSET = 0.1
_DAV2_EMBEDDINGS = None


def _dav2_embeddings_class():
    global _DAV2_EMBEDDINGS
    if _DAV2_EMBEDDINGS is None:
        from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

        def interpolate_pos_encoding(self, embeddings: torch.Tensor, height: int, width: int) -> torch.Tensor:
            return dav2_position_embeddings(self.position_embeddings, height, width, _patch_hw(self))

        cls = type("DepthAnythingV2Embeddings", (Dinov2Embeddings,),
                   {"interpolate_pos_encoding": interpolate_pos_encoding, "__module__": __name__,
                    "__doc__": "Dinov2Embeddings with Depth-Anything-V2's position-embedding interpolation."})
        _DAV2_EMBEDDINGS = cls
    return _DAV2_EMBEDDINGS


def __getattr__(name):  # lets pickle find the lazily made class (transformers is imported only when needed)
    if name == "DepthAnythingV2Embeddings":
        return _dav2_embeddings_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _patch_hw(emb) -> tuple[int, int]:
    p = emb.patch_embeddings.patch_size
    return (int(p[0]), int(p[1])) if isinstance(p, (tuple, list)) else (int(p), int(p))


def dav2_position_embeddings(pos: torch.Tensor, height: int, width: int, patch: tuple[int, int],
                             offset: float = DAV2_INTERPOLATE_OFFSET) -> torch.Tensor:
    """(1, 1 + N, C) stored embeddings -> (1, 1 + h*w, C) for an input of height x width pixels, as DA-V2 does."""
    n = pos.shape[1] - 1
    rows, cols = int(height) // patch[0], int(width) // patch[1]
    if rows * cols == n and int(height) == int(width):  # the original skips only square inputs of the stored grid
        return pos
    side = int(round(math.sqrt(n)))
    if side * side != n:
        raise ValueError(f"position embeddings of {n} patches are not a square grid")
    dim = pos.shape[-1]
    grid = pos[:, 1:].float().reshape(1, side, side, dim).permute(0, 3, 1, 2)
    out = torch.nn.functional.interpolate(grid, scale_factor=((rows + offset) / side, (cols + offset) / side),
                                          mode="bicubic", align_corners=False, antialias=False)
    if tuple(out.shape[-2:]) != (rows, cols):
        raise ValueError(f"position-embedding interpolation gave {tuple(out.shape[-2:])}, expected {(rows, cols)}")
    out = out.permute(0, 2, 3, 1).reshape(1, rows * cols, dim).to(pos.dtype)
    return torch.cat([pos[:, :1], out], dim=1)


def use_depth_anything_positions(model: nn.Module) -> nn.Module:
    """Give every ``Dinov2Embeddings`` inside ``model`` DA-V2's interpolation (in place; returns the model)."""
    from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

    cls = _dav2_embeddings_class()
    for m in model.modules():
        if isinstance(m, Dinov2Embeddings) and not isinstance(m, cls):
            m.__class__ = cls
    return model


def dinov2_patch_tokens(model: nn.Module, images: torch.Tensor, layer: int | None = None) -> torch.Tensor:
    """Patch tokens (B, (S/p)^2, C) after the final LayerNorm, class token dropped: of the last block, or of
    block ``layer`` (0-based; DINOv2's ``get_intermediate_layers(x, [layer])`` with ``norm=True``)."""
    last = model.config.num_hidden_layers - 1
    if layer is None or int(layer) == last:
        return model(pixel_values=images).last_hidden_state[:, 1:, :]
    out = model(pixel_values=images, output_hidden_states=True)
    return model.layernorm(out.hidden_states[int(layer) + 1])[:, 1:, :]


def set_frozen(module: nn.Module, frozen: bool) -> None:
    for p in module.parameters():
        p.requires_grad_(not frozen)
