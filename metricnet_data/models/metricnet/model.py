"""MetricNet (`scalenet` in the CLI): predicts the metric scale phi of a normalised trajectory from the current frame.

Architecture (``specs/method.md``; the defaults below are the paper's):

* waypoint token: Conv1d(2->64, k3, s2, p1) -> BN -> GELU -> Conv1d(64->128, k3, s2, p1) -> BN -> GELU ->
  flatten (128 x 2 = 256) -> Linear(256->D) -> BN -> GELU: one token;
* image tokens: EfficientNet-B0 ``extract_features`` (7 x 7 x 1280 at 224) -> residual projection block to D
  (``encoder: lite0``: EfficientNet-Lite0 from the installed ImageNet weights, its BatchNorms and their running
  statistics kept as MetricNet keeps B0's, trained end to end; the same 7 x 7 x 1280 grid);
* depth tokens: DINOv2 ViT-S/14 (Depth-Anything-V2's encoder), last block after the final LayerNorm, class token
  dropped (16 x 16 = 256 tokens of 384 at 224) -> residual MLP block to D; frozen by default;
* transformer encoder over [CLS, image, depth, waypoint] (307 tokens at the paper config): 3 layers, 6 heads,
  D 384, feed-forward 1536, dropout 0.1, fixed sinusoidal positions;
* head on CLS: LayerNorm -> Linear(D->128) -> GELU -> Linear(128->64) -> GELU -> Linear(64->1), in millimetres;
* loss: lambda * MSE(phi_pred_mm, phi_gt_mm), lambda = 1e-3.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from ...core.checks import is_real
from ..encoders.backbones import (
    DepthEncoderConfig,
    EfficientNetConfig,
    build_dinov2,
    dinov2_patch_tokens,
    efficientnet_feature_dim,
    efficientnet_feature_grid,
    set_frozen,
)
from ..encoders.image_encoders import build_image_encoder, check_image_encoder

MM_PER_M = 1000.0
LOSSES = ("mse_mm", "log_mse", "log_l1")
MAX_IMAGE_SIZE = 1024  # pixels a side: every frame is resized to it, so a crafted checkpoint must not reach an allocation


@dataclass
class MetricNetConfig:
    image_size: int = 224
    horizon: int = 8
    d_model: int = 384
    num_layers: int = 3
    num_heads: int = 6
    ff_dim: int = 1536
    dropout: float = 0.1
    loss_lambda: float = 1e-3
    use_depth: bool = True
    # the paper's lambda * MSE in mm; "log_mse": MSE of log phi (scale-relative errors); "log_l1": L1 of log phi
    # (its minimiser is the median of phi given the input, the prediction that minimises the MAE)
    loss: str = "mse_mm"
    # weight of an auxiliary training target (0: none, the paper): the log range of each image cell, from the
    # renderer's depth, predicted from the image tokens by a small head; inference stays RGB + waypoints
    aux_depth: float = 0.0
    # frozen cached features instead of images (training/features.py): {encoder: lite0, input_size: [w, h]}
    features: dict | None = None
    # the image encoder: "effnet" (the EfficientNet of `effnet`, B0 in the paper) or "lite0" (EfficientNet-Lite0
    # from the ImageNet weights installed with the package, BatchNorm and its statistics kept, trained end to end)
    encoder: str = "effnet"
    effnet: EfficientNetConfig = field(default_factory=EfficientNetConfig)
    depth: DepthEncoderConfig = field(default_factory=DepthEncoderConfig)

    @classmethod
    def from_dict(cls, d: dict | None) -> "MetricNetConfig":
        d = dict(d or {})
        if d.get("loss", "mse_mm") not in LOSSES:
            raise ValueError(f"MetricNet loss must be one of {', '.join(LOSSES)}, got {d.get('loss')!r}")
        size = d.get("image_size", 224)
        if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= MAX_IMAGE_SIZE:
            raise ValueError(f"MetricNet image_size must be a whole number of pixels in 16..{MAX_IMAGE_SIZE} "
                             f"(got {size!r})")
        aux = d.get("aux_depth", 0.0)
        if not is_real(aux, 0, 1e3, hi_open=True):
            raise ValueError(f"model.aux_depth must be a weight >= 0 (got {aux!r})")
        if "aux_depth" in d:
            d["aux_depth"] = float(aux)  # a NumPy scalar would not survive the checkpoint's JSON
        check_image_encoder(d.get("encoder", "effnet"), d.get("features"))
        if d.get("features"):
            from ..encoders.frame_encoder import check_feature_config

            check_feature_config(d["features"])
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown MetricNet model settings {unknown} (known: {sorted(cls.__dataclass_fields__)})")
        from ...core.settings import check_section, defaults_of

        d = check_section(d, defaults_of(cls), "model")  # types, finite numbers, bounds on every size
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d and k not in ("effnet", "depth")}
        return cls(
            **known,
            effnet=EfficientNetConfig.from_dict(d.get("effnet")),
            depth=DepthEncoderConfig.from_dict(d.get("depth")),
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def image_grid(self) -> tuple[int, int]:
        """(h, w) of the image tokens (row-major), over the 4:3 crop the frames are cut to."""
        if self.features:
            from ..encoders.lite0 import layer_grid

            return layer_grid(self.features.get("input_size", (128, 96)))  # the 1/32 grid the head ends on
        g = efficientnet_feature_grid(self.image_size)
        return g, g

    @property
    def image_tokens(self) -> int:
        gh, gw = self.image_grid
        return gh * gw

    @property
    def depth_tokens(self) -> int:
        if self.features and self.use_depth:
            raise ValueError("a cached-feature MetricNet has no depth tokens: set use_depth: false")
        return (self.image_size // self.depth.patch_size) ** 2 if self.use_depth else 0

    @property
    def num_tokens(self) -> int:
        """CLS + image + depth + waypoint tokens (307 at the paper config)."""
        return 1 + self.image_tokens + self.depth_tokens + 1


def sinusoidal_table(length: int, dim: int) -> torch.Tensor:
    """Fixed (length, dim) sine/cosine position table (Vaswani et al.)."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    i = torch.arange(0, dim, 2, dtype=torch.float32)
    freq = torch.exp(-math.log(10000.0) * i / dim)
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq[: table[:, 1::2].shape[1]])
    return table


class ResidualProjection(nn.Module):
    """Linear projection to D followed by one residual MLP block: y = P x; y + MLP(LN(y))."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or out_dim
        self.proj = nn.Linear(in_dim, out_dim)
        self.norm = nn.LayerNorm(out_dim)
        self.fc1 = nn.Linear(out_dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.proj(x)
        return y + self.fc2(self.act(self.fc1(self.norm(y))))


class WaypointEncoder(nn.Module):
    """(B, H, 2) normalised waypoints -> (B, D): the 1-D conv encoder of the paper."""

    def __init__(self, horizon: int, d_model: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(2, 64, kernel_size=3, stride=2, padding=1),
            nn.BatchNorm1d(64),
            nn.GELU(),
            nn.Conv1d(64, 128, kernel_size=3, stride=2, padding=1),
            nn.BatchNorm1d(128),
            nn.GELU(),
            nn.Flatten(),
        )
        length = horizon
        for _ in range(2):
            length = (length + 2 - 3) // 2 + 1
        self.flat_dim = 128 * length  # 256 for the 8-waypoint horizon
        self.out = nn.Sequential(nn.Linear(self.flat_dim, d_model), nn.BatchNorm1d(d_model), nn.GELU())

    def forward(self, waypoints: torch.Tensor) -> torch.Tensor:
        return self.out(self.net(waypoints.transpose(1, 2)))


class MetricNet(nn.Module):
    def __init__(self, cfg: MetricNetConfig | dict | None = None):
        super().__init__()
        cfg = cfg if isinstance(cfg, MetricNetConfig) else MetricNetConfig.from_dict(cfg)
        self.cfg = cfg
        D = cfg.d_model
        if cfg.features:
            from ..encoders.lite0 import HEAD_CHANNELS, Lite0Head

            # the encoder is frozen and cached up to features.layer; what follows it (Lite0's 1x1 head on the
            # trunk, or stages 6-7 and the head on stride16) trains from the pretrained values (load_pretrained)
            self.image_encoder = None
            self.feature_head = Lite0Head(from_layer=cfg.features.get("layer", "trunk"))
            self.image_proj = ResidualProjection(HEAD_CHANNELS, D)
        else:
            self.feature_head = None
            self.image_encoder = build_image_encoder(cfg.encoder, cfg.effnet, cfg.image_size)
            self.image_proj = ResidualProjection(efficientnet_feature_dim(self.image_encoder), D)
        if cfg.use_depth:
            if cfg.image_size % cfg.depth.patch_size:
                raise ValueError(
                    f"image_size {cfg.image_size} is not a multiple of the depth patch size {cfg.depth.patch_size}"
                )
            self.depth_encoder = build_dinov2(cfg.depth)
            self.depth_proj = ResidualProjection(cfg.depth.hidden_size, D)
            set_frozen(self.depth_encoder, cfg.depth.frozen)
        else:
            self.depth_encoder = None
            self.depth_proj = None
        # the auxiliary depth head: each image token -> its cell's log range (training only)
        self.depth_head = nn.Sequential(nn.Linear(D, 64), nn.GELU(), nn.Linear(64, 1)) if cfg.aux_depth else None
        self.waypoint_encoder = WaypointEncoder(cfg.horizon, D)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        nn.init.normal_(self.cls_token, std=0.02)
        self.register_buffer("positions", sinusoidal_table(cfg.num_tokens, D)[None], persistent=False)
        layer = nn.TransformerEncoderLayer(
            D, cfg.num_heads, cfg.ff_dim, cfg.dropout, activation="gelu", batch_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.head = nn.Sequential(
            nn.LayerNorm(D),
            nn.Linear(D, 128),
            nn.GELU(),
            nn.Linear(128, 64),
            nn.GELU(),
            nn.Linear(64, 1),
        )

    # A frozen depth encoder stays in eval mode (no dropout / drop-path) while the rest trains.
    def train(self, mode: bool = True):
        super().train(mode)
        if self.depth_encoder is not None and self.cfg.depth.frozen:
            self.depth_encoder.eval()
        return self

    def set_output_bias_mm(self, value_mm: float) -> None:
        """Start the head at a given scale (the training-set mean phi): only an initialisation."""
        with torch.no_grad():
            v = math.log(max(float(value_mm), 1e-3)) if self.cfg.loss != "mse_mm" else float(value_mm)
            self.head[-1].bias.fill_(v)

    def frame_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Image (+ depth) tokens (B, T, D) of preprocessed frames (or cached trunk features), before positions."""
        if self.feature_head is not None:
            feats = self.feature_head(images.float())  # cached (B, C, h, w) -> (B, 1280, h', w') on the 1/32 grid
            return self.image_proj(feats.flatten(2).transpose(1, 2))
        feats = self.image_encoder.extract_features(images)  # (B, F, h, w)
        parts = [self.image_proj(feats.flatten(2).transpose(1, 2))]
        if self.depth_encoder is not None:
            if self.cfg.depth.frozen:
                with torch.no_grad():
                    depth = dinov2_patch_tokens(self.depth_encoder, images)
            else:
                depth = dinov2_patch_tokens(self.depth_encoder, images)
            parts.append(self.depth_proj(depth))
        return torch.cat(parts, dim=1)

    def tokens(self, frame_tokens: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        """The (B, num_tokens, D) input sequence [CLS, image, depth, waypoint] with positions added."""
        B = waypoints.shape[0]
        if frame_tokens.shape[0] != B:
            frame_tokens = frame_tokens.expand(B, -1, -1)
        seq = torch.cat(
            [self.cls_token.expand(B, -1, -1), frame_tokens, self.waypoint_encoder(waypoints)[:, None, :]], dim=1
        )
        if seq.shape[1] != self.positions.shape[1]:
            raise ValueError(
                f"MetricNet got {seq.shape[1]} tokens, configured for {self.positions.shape[1]} "
                f"(check the image size against image_size {self.cfg.image_size})"
            )
        return seq + self.positions.to(seq.dtype)

    def forward_tokens(self, frame_tokens: torch.Tensor, waypoints: torch.Tensor) -> torch.Tensor:
        out = self.transformer(self.tokens(frame_tokens, waypoints))
        y = self.head(out[:, 0]).squeeze(-1)
        # log losses: the head predicts log(phi in mm); the output stays in mm either way
        return torch.exp(y.float().clamp(-10.0, 12.0)) if self.cfg.loss != "mse_mm" else y

    def forward(self, images: torch.Tensor, waypoints: torch.Tensor, return_depth: bool = False):
        """phi in millimetres, shape (B,). ``images`` ImageNet-normalised (B, 3, S, S) or one frame (1, 3, S, S)
        shared by all B trajectories; ``waypoints`` (B, H, 2) with mean step 1. ``return_depth`` (training with
        ``aux_depth``): also the (B, h*w) log range predicted for each image cell."""
        ft = self.frame_tokens(images)
        phi = self.forward_tokens(ft, waypoints)
        if not return_depth:
            return phi
        if self.depth_head is None:
            raise ValueError("this MetricNet has no depth head (model.aux_depth is 0)")
        gh, gw = self.cfg.image_grid
        return phi, self.depth_head(ft[:, : gh * gw]).squeeze(-1).float()

    def loss(self, phi_pred_mm: torch.Tensor, phi_gt_m: torch.Tensor) -> torch.Tensor:
        if self.cfg.loss != "mse_mm":
            err = torch.log(phi_pred_mm.float()) - torch.log(phi_gt_m.float() * MM_PER_M)
            return torch.mean(err.abs() if self.cfg.loss == "log_l1" else err ** 2)
        return self.cfg.loss_lambda * torch.mean((phi_pred_mm.float() - phi_gt_m.float() * MM_PER_M) ** 2)

    @staticmethod
    def depth_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Masked MSE of log range over the image cells (0 when no cell has depth)."""
        m = mask.float()
        return ((pred.float() - target.float()) ** 2 * m).sum() / m.sum().clamp_min(1.0)


def renormalise_mean_step_torch(waypoints: torch.Tensor, eps: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., H, 2) waypoints rescaled to mean step 1 (origin -> wp1 included); returns (waypoints, old mean step)."""
    origin = torch.zeros_like(waypoints[..., :1, :])
    steps = torch.linalg.vector_norm(torch.diff(torch.cat([origin, waypoints], dim=-2), dim=-2), dim=-1)
    phi = steps.mean(dim=-1)
    return waypoints / phi.clamp_min(eps)[..., None, None], phi


@torch.no_grad()
def scale_trajectories(model: MetricNet, frames: torch.Tensor, waypoints_norm: torch.Tensor) -> torch.Tensor:
    """Metric waypoints (K, H, 2) in metres from normalised ones of any mean step.

    ``frames``: preprocessed (K, 3, S, S) or one frame (1, 3, S, S) / (3, S, S) shared by all K trajectories.
    The trajectories are renormalised to mean step 1 first (what MetricNet saw in training), then multiplied by
    the predicted phi.
    """
    was_training = model.training
    model.eval()
    wp = torch.as_tensor(waypoints_norm, dtype=torch.float32)
    if wp.ndim == 2:
        wp = wp[None]
    wp1, _ = renormalise_mean_step_torch(wp)
    fr = frames if frames.ndim == 4 else frames[None]
    dev = next(model.parameters()).device
    phi_m = model(fr.to(dev), wp1.to(dev)).float().cpu() / MM_PER_M
    model.train(was_training)
    return wp1 * phi_m[:, None, None]
