"""NoMaD: goal-masked vision encoder + temporal-distance head + DDPM over normalised action deltas.

* observation encoder: EfficientNet-B0 (random init, BatchNorm replaced by GroupNorm) applied to each of the
  ``context`` frames (oldest first, current last), average-pooled and projected to ``encoding`` (256);
* goal encoder: EfficientNet-B0 over [current, goal] stacked on channels (6 channels) -> ``encoding``;
* ``encoder: lite0`` puts EfficientNet-Lite0 (``lite0.Lite0Encoder``) in both places instead, initialised from the
  ImageNet weights installed with the package and trained end to end; its BatchNorms become GroupNorms with the
  pretrained affine weights, NoMaD's rule for B0 (per-sample statistics: the same in training, under the EMA
  weights and at deployment's batch of one);
* a transformer (4 layers, 4 heads, width 256) over [obs_1..obs_C, goal] with fixed sinusoidal positions; goal
  masking: the goal token is removed from attention and from the average pool when ``goal_mask`` is 1
  (probability 0.5 in training; always for exploration);
* the context vector (mean of the unmasked output tokens) conditions a 1-D U-Net noise predictor (FiLM) and a
  distance head (256 -> 64 -> 16 -> 1, regression of the temporal distance, classes 0..max_goal_dist);
* DDPM with 10 steps, squared-cosine schedule, epsilon prediction, clipped x0 (diffusers' ``DDPMScheduler``);
* loss = alpha * distance MSE (goal not masked) + (1 - alpha) * noise MSE masked by ``action_mask``, alpha 1e-4.

Action space: ``actions`` (B, 8, 2) are per-step deltas of the normalised trajectory mapped to [-1, 1] with
per-axis min/max statistics (``DeltaNormaliser``); waypoints are the cumulative sum of the unmapped deltas.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import torch
from torch import nn

from ...core.checks import is_real
from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from ..encoders.backbones import (
    DepthEncoderConfig,
    EfficientNetConfig,
    efficientnet_feature_dim,
    replace_batchnorm_with_groupnorm,
)
from ..encoders.image_encoders import build_image_encoder, check_image_encoder
from ..metricnet.model import sinusoidal_table
from .unet1d import ConditionalUnet1D

Guidance = Callable[[torch.Tensor, int, int], "torch.Tensor | None"]


@dataclass
class PolicyConfig:
    image_size: int = 96
    context: int = 4  # frames including the current one
    horizon: int = 8
    encoding: int = 256
    num_layers: int = 4
    num_heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.0  # transformer dropout (official NoMaD: 0.1, torch's default it leaves in place)
    goal_mask_prob: float = 0.5
    max_goal_dist: int = 20
    alpha: float = 1e-4
    down_dims: tuple[int, ...] = (64, 128, 256)
    time_embed_dim: int = 256
    unet_kernel: int = 5  # official NoMaD: 3 (diffusion_policy's default; NoMaD does not pass it)
    unet_groups: int = 8
    cond_predict_scale: bool = True  # FiLM scale + shift; official NoMaD: False (shift only)
    pool_dropout: float = 0.0  # dropout on the pooled EfficientNet features; official NoMaD: 0.2 (B0's _dropout)
    groupnorm_eps: float | None = None  # eps of the GroupNorms replacing BatchNorm (None: BN's 1e-3); official 1e-5
    num_steps: int = 10  # DDPM steps / Euler steps
    # noise levels (DDPM steps / flow times) drawn per training sample, its context encoded once: the paper's 1;
    # k > 1 trains the denoiser k times per encoder pass (the CPU recipes: more denoiser training per second)
    noise_draws: int = 1
    # training only (a CPU-recipe option, not the paper's): weight of an auxiliary L1 regression of the normalised
    # actions from the context encoding, on goal-conditioned samples with an action label; sampling never calls
    # the head. 0 (the paper): no head.
    aux_waypoints: float = 0.0
    beta_schedule: str = "squaredcos_cap_v2"
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    # the image encoders: "effnet" (the EfficientNet of `effnet`, B0 in the paper) or "lite0" (EfficientNet-Lite0
    # from the ImageNet weights installed with the package, BatchNorm -> GroupNorm like B0, trained end to end)
    encoder: str = "effnet"
    effnet: EfficientNetConfig = field(default_factory=EfficientNetConfig)
    depth: DepthEncoderConfig = field(default_factory=DepthEncoderConfig)  # FlowNav only
    depth_image_size: int = 224  # FlowNav only: the current frame is resized to this for the DINOv2 token
    use_depth: bool = True  # FlowNav only: false drops the depth token (no depth weights: the CPU recipes)
    # FlowNav only: how the depth token is made and placed (models/flownav.py). "mean": the mean patch token,
    # Linear(hidden -> encoding), appended after the goal token, the exact goal-masked mean. "nomad_vint": the
    # MetricNet benchmark's FlowNav (NoMaD_ViNT with a depth encoder): the current frame zero-padded to
    # depth_image_size, the patch tokens of DINOv2 block depth_layer pooled to depth_pool along the tokens
    # (AdaptiveAvgPool1d), flattened channel-major, Linear(hidden * depth_pool -> encoding); the token sits
    # between the observation tokens and the goal token, and a goal-masked row is averaged as NoMaD_ViNT does it.
    depth_branch: str = "mean"
    depth_layer: int | None = None  # DINOv2 block (0-based) whose LayerNorm'd patch tokens are used; None: the last
    depth_pool: int = 64  # nomad_vint: tokens after AdaptiveAvgPool1d
    # FlowNav only: the flow time t in [0, 1] is multiplied by this before the U-Net's sinusoidal embedding
    # (the original FlowNav passes t itself: 1.0)
    flow_time_scale: float = 100.0
    # frozen cached features instead of images (models/feature_policy.py): {encoder: lite0, input_size: [w, h]}
    features: dict | None = None

    @classmethod
    def from_dict(cls, d: dict | None) -> "PolicyConfig":
        d = dict(d or {})
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown policy model settings {unknown} (known: {sorted(cls.__dataclass_fields__)})")
        from ...core.settings import check_section, defaults_of

        d = check_section(d, defaults_of(cls), "model")  # types, finite numbers, bounds on every size
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d and k not in ("effnet", "depth")}
        nd = known.get("noise_draws", 1)
        if not isinstance(nd, int) or isinstance(nd, bool) or not 1 <= nd <= 64:
            raise ValueError(f"noise_draws must be a whole number in [1, 64] (got {nd!r})")
        aw = known.get("aux_waypoints", 0.0)
        if not is_real(aw, 0, 1e3, hi_open=True):
            raise ValueError(f"aux_waypoints must be a weight in [0, 1000) (got {aw!r})")
        if "aux_waypoints" in known:
            known["aux_waypoints"] = float(aw)  # a NumPy scalar would not survive the checkpoint's JSON
        check_image_encoder(known.get("encoder", "effnet"), known.get("features"))
        if known.get("features"):
            from ..encoders.frame_encoder import check_feature_config

            check_feature_config(known["features"])
        if "down_dims" in known:
            known["down_dims"] = tuple(int(x) for x in known["down_dims"])
        check_depth_branch(known)
        return cls(
            **known,
            effnet=EfficientNetConfig.from_dict(d.get("effnet")),
            depth=DepthEncoderConfig.from_dict(d.get("depth")),
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d


DEPTH_BRANCHES = ("mean", "nomad_vint")


def check_depth_branch(known: dict) -> None:
    """Validate (and normalise in place) the FlowNav depth-token settings of a policy config dict."""
    br = known.get("depth_branch", "mean")
    if br not in DEPTH_BRANCHES:
        raise ValueError(f"depth_branch must be one of {list(DEPTH_BRANCHES)} (got {br!r})")
    layer = known.get("depth_layer")
    if layer is not None and (not isinstance(layer, int) or isinstance(layer, bool) or not 0 <= layer < 1000):
        raise ValueError(f"depth_layer must be a block index >= 0 or null (the last block) (got {layer!r})")
    pool = known.get("depth_pool", 64)
    if not isinstance(pool, int) or isinstance(pool, bool) or not 1 <= pool <= 4096:
        raise ValueError(f"depth_pool must be a whole number in [1, 4096] (got {pool!r})")
    ts = known.get("flow_time_scale", 100.0)
    if not is_real(ts, 1e-6, 1e6):
        raise ValueError(f"flow_time_scale must be a number in [1e-6, 1e6] (got {ts!r})")
    if "flow_time_scale" in known:
        known["flow_time_scale"] = float(ts)
    if br == "nomad_vint" and known.get("features"):
        raise ValueError("depth_branch nomad_vint reads the current frame's pixels; a cached-feature policy "
                         "(model.features) has none")


class DeltaNormaliser(nn.Module):
    """Per-axis min/max of the normalised deltas; maps deltas <-> [-1, 1] and actions <-> waypoints (torch)."""

    def __init__(self, dmin=NOMAD_DELTA_MIN, dmax=NOMAD_DELTA_MAX):
        super().__init__()
        self.register_buffer("dmin", torch.tensor(dmin, dtype=torch.float32))
        self.register_buffer("dmax", torch.tensor(dmax, dtype=torch.float32))

    def span(self) -> torch.Tensor:
        s = self.dmax - self.dmin
        return torch.where(s > 0, s, torch.ones_like(s))

    def to_unit(self, d: torch.Tensor) -> torch.Tensor:
        return (d - self.dmin) / self.span() * 2.0 - 1.0

    def from_unit(self, a: torch.Tensor) -> torch.Tensor:
        return (a + 1.0) / 2.0 * self.span() + self.dmin

    def actions_to_waypoints(self, a: torch.Tensor) -> torch.Tensor:
        return torch.cumsum(self.from_unit(a), dim=-2)

    def waypoints_to_actions(self, w: torch.Tensor) -> torch.Tensor:
        origin = torch.zeros_like(w[..., :1, :])
        return self.to_unit(torch.diff(torch.cat([origin, w], dim=-2), dim=-2))


class VisionGoalEncoder(nn.Module):
    """[context frames, goal] -> (B, encoding) context vector with goal masking."""

    def __init__(self, cfg: PolicyConfig, extra_tokens: int = 0):
        super().__init__()
        self.cfg = cfg
        E = cfg.encoding
        eps = cfg.groupnorm_eps
        enc = cfg.encoder
        self.obs_encoder = replace_batchnorm_with_groupnorm(build_image_encoder(enc, cfg.effnet, cfg.image_size, 3),
                                                            eps=eps)
        self.goal_encoder = replace_batchnorm_with_groupnorm(build_image_encoder(enc, cfg.effnet, cfg.image_size, 6),
                                                             eps=eps)
        self.pool_dropout = nn.Dropout(cfg.pool_dropout)
        self.obs_proj = nn.Linear(efficientnet_feature_dim(self.obs_encoder), E)
        self.goal_proj = nn.Linear(efficientnet_feature_dim(self.goal_encoder), E)
        self.num_tokens = cfg.context + 1 + extra_tokens
        self.register_buffer("positions", sinusoidal_table(self.num_tokens, E)[None], persistent=False)
        layer = nn.TransformerEncoderLayer(
            E, cfg.num_heads, cfg.ff_mult * E, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)

    def _pool(self, net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        return self.pool_dropout(net.extract_features(x).mean(dim=(2, 3)))

    def forward(
        self,
        obs: torch.Tensor,
        goal: torch.Tensor,
        goal_mask: torch.Tensor,
        extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """obs (B, 3*C, S, S) oldest first; goal (B, 3, S, S); goal_mask (B,) 1 = masked; extra (B, k, E) tokens."""
        B, C3, S, _ = obs.shape
        C = C3 // 3
        frames = obs.reshape(B * C, 3, S, S)
        obs_tok = self.obs_proj(self._pool(self.obs_encoder, frames)).reshape(B, C, -1)
        current = obs[:, -3:]
        goal_tok = self.goal_proj(self._pool(self.goal_encoder, torch.cat([current, goal], dim=1)))[:, None]
        nomad_vint = self.cfg.depth_branch == "nomad_vint"
        return goal_masked_context(self.transformer, self.positions, obs_tok, goal_tok, goal_mask, extra,
                                   extra_before_goal=nomad_vint, average="nomad_vint" if nomad_vint else "exact")


def goal_masked_context(transformer: nn.Module, positions: torch.Tensor, obs_tok: torch.Tensor, goal_tok: torch.Tensor,
                        goal_mask: torch.Tensor, extra: torch.Tensor | None = None, extra_before_goal: bool = False,
                        average: str = "exact") -> torch.Tensor:
    """NoMaD's context vector: [obs_1..obs_C, goal, extra...] (``extra_before_goal``: [obs_1..obs_C, extra...,
    goal]) + positions through ``transformer``, the goal token removed from attention where ``goal_mask`` (B,)
    is 1. obs_tok (B, C, E), goal_tok (B, 1, E), extra (B, k, E) or None -> (B, E).

    ``average``: "exact", the mean of the tokens attended to; "nomad_vint", NoMaD_ViNT's rule: every token
    times a weight, then the mean over all T tokens, the weight being 0 for a masked goal, (C + 1) / C for the
    other tokens of a masked row and 1 in an unmasked row. With T = C + 1 (NoMaD: no extra token) both are the
    same; with one extra token a masked row sums its C + 1 tokens times (C + 1) / (C (C + 2)) instead of 1 / (C + 1).
    """
    B, C = obs_tok.shape[:2]
    extras = [extra] if extra is not None else []
    parts = [obs_tok, *extras, goal_tok] if extra_before_goal else [obs_tok, goal_tok, *extras]
    goal_at = C + (extra.shape[1] if extra is not None and extra_before_goal else 0)
    seq = torch.cat(parts, dim=1) + positions.to(obs_tok.dtype)
    pad = torch.zeros(B, seq.shape[1], dtype=torch.bool, device=seq.device)
    pad[:, goal_at] = goal_mask.bool()
    out = transformer(seq, src_key_padding_mask=pad)
    if average == "nomad_vint":
        masked_row = goal_mask.bool()[:, None].expand_as(pad)
        weight = torch.where(masked_row, torch.full_like(out[..., 0], (C + 1) / C), torch.ones_like(out[..., 0]))
        weight = weight.masked_fill(pad, 0.0)
        return (out * weight[..., None]).mean(dim=1)
    if average != "exact":
        raise ValueError(f"average must be exact or nomad_vint (got {average!r})")
    keep = (~pad).to(out.dtype)[..., None]
    return (out * keep).sum(1) / keep.sum(1)


def distance_head(E: int) -> nn.Module:
    return nn.Sequential(nn.Linear(E, E // 4), nn.ReLU(), nn.Linear(E // 4, E // 16), nn.ReLU(), nn.Linear(E // 16, 1))


def batch_start(ctx: torch.Tensor, counts: list[int], generators: list, horizon: int):
    """The start of a batched sampling over R runs: each run's row span, the total rows, each row's context
    (run r's context repeated counts[r] times) and the initial noise, drawn per run from its own generator on the
    CPU (so a run's noise does not depend on the batch) and moved to the context's device."""
    spans = sample_spans(counts)
    cond = torch.cat([ctx[r:r + 1].expand(k, -1) for r, k in enumerate(counts)])
    x = torch.cat([torch.randn((k, horizon, 2), generator=g, device="cpu")
                   for k, g in zip(counts, generators)]).to(ctx.device)
    return spans, spans[-1][1], cond, x


def _vectorised_ddpm(sched) -> bool:
    """Whether ``_ddpm_step`` reproduces ``sched.step`` (NoMaD's settings: epsilon prediction, clipped x0, the
    fixed-small variance, no thresholding)."""
    c = sched.config
    return (c.prediction_type == "epsilon" and bool(c.clip_sample) and not c.thresholding
            and c.variance_type == "fixed_small")


def _ddpm_step(sched, eps: torch.Tensor, t: int, x: torch.Tensor, spans: list, generators: list):
    """diffusers' ``DDPMScheduler.step`` on every row at once: the same elementwise arithmetic with the same
    scalar tensors, so each row gets the bits a per-run call gives it; the variance noise is drawn per run from
    its own generator, in run order (one draw a step, as the per-run call draws). Returns (prev, x0)."""
    from diffusers.utils.torch_utils import randn_tensor

    prev_t = sched.previous_timestep(t)
    alpha_prod_t = sched.alphas_cumprod[t]
    alpha_prod_t_prev = sched.alphas_cumprod[prev_t] if prev_t >= 0 else sched.one
    beta_prod_t = 1 - alpha_prod_t
    beta_prod_t_prev = 1 - alpha_prod_t_prev
    current_alpha_t = alpha_prod_t / alpha_prod_t_prev
    current_beta_t = 1 - current_alpha_t
    x0 = (x - beta_prod_t ** (0.5) * eps) / alpha_prod_t ** (0.5)
    r = sched.config.clip_sample_range
    x0 = x0.clamp(-r, r)
    x0_coeff = (alpha_prod_t_prev ** (0.5) * current_beta_t) / beta_prod_t
    x_coeff = current_alpha_t ** (0.5) * beta_prod_t_prev / beta_prod_t
    prev = x0_coeff * x0 + x_coeff * x
    if t > 0:
        noise = torch.cat([randn_tensor(eps[a:b].shape, generator=g, device=eps.device, dtype=eps.dtype)
                           for (a, b), g in zip(spans, generators)])
        prev = prev + (sched._get_variance(t) ** 0.5) * noise
    return prev, x0


def sample_spans(counts: list[int]) -> list[tuple[int, int]]:
    """(start, end) rows of each run in a batch of runs x samples."""
    out, a = [], 0
    for k in counts:
        if int(k) < 1:
            raise ValueError(f"each run draws at least one sample (got {k})")
        out.append((a, a + int(k)))
        a += int(k)
    if not out:
        raise ValueError("no runs to sample for")
    return out


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of per-sample values (B, ...) over the samples where mask (B,) is 1; 0 when none is."""
    v = values.reshape(values.shape[0], -1).mean(dim=1)
    m = mask.to(v.dtype)
    return (v * m).sum() / m.sum().clamp_min(1.0)


class NoMaD(nn.Module):
    kind = "nomad"

    def __init__(self, cfg: PolicyConfig | dict | None = None, delta_min=NOMAD_DELTA_MIN, delta_max=NOMAD_DELTA_MAX):
        super().__init__()
        cfg = cfg if isinstance(cfg, PolicyConfig) else PolicyConfig.from_dict(cfg)
        self.cfg = cfg
        self.encoder = VisionGoalEncoder(cfg, extra_tokens=self._extra_tokens())
        self.noise_net = ConditionalUnet1D(
            input_dim=2,
            cond_dim=cfg.encoding,
            down_dims=cfg.down_dims,
            time_embed_dim=cfg.time_embed_dim,
            kernel_size=cfg.unet_kernel,
            groups=cfg.unet_groups,
            time_scale=self._time_scale(),
            cond_predict_scale=cfg.cond_predict_scale,
        )
        self.dist_head = distance_head(cfg.encoding)
        E = cfg.encoding
        self.aux_head = (nn.Sequential(nn.Linear(E, E), nn.GELU(), nn.Linear(E, cfg.horizon * 2))
                         if cfg.aux_waypoints > 0 else None)
        self.normaliser = DeltaNormaliser(delta_min, delta_max)
        self._build_sampler()
        self._fast = False  # fast_sampling(): the U-Net's sampling form, traced
        self._sample_net = None  # (sampling form, plain U-Net), both traced: plain objects, not submodules
        self._sample_key = None
        self._sample_tensors = None  # the U-Net's parameters and buffers, listed once

    def fast_sampling(self, on: bool = True) -> "NoMaD":
        """Sample with the U-Net's sampling form (``unet1d.SamplingUnet1D``: dense convolutions, the time MLP once
        a step, the FiLM projections once per run), traced (``tracing.TracedPerSignature``, one trace for every
        batch size): the function of the eager U-Net from the same weights, within float32 rounding (about 1e-6),
        2-3x faster on the closed loop's rows. ``METRICNET_FAST_UNET=0`` samples with the plain U-Net, traced per
        signature (its eager numbers, bit for bit). Inference handles turn it on; training never does. The
        sampling form is a snapshot of the weights, rebuilt whenever a parameter changes in place (its version
        counter)."""
        self._fast = bool(on)
        self._sample_net = None
        self._sample_key = None
        self._sample_tensors = None
        return self

    def _sampling_unet(self):
        """(the traced sampling form or None, the traced plain U-Net or None) for the current weights."""
        if not getattr(self, "_fast", False):
            return None, None
        from ..tracing import TracedPerSignature
        from .unet1d import SamplingUnet1D

        # the tensors are listed once (walking the module tree every denoising step cost 3% of a closed-loop run);
        # each call compares their version counters, which every in-place change (an optimiser step,
        # load_state_dict, ``mul_``) bumps, and their storage, which a move (``.to``, ``.double()``) changes. A
        # parameter replaced by another object needs ``fast_sampling()`` again.
        if self._sample_tensors is None:
            self._sample_tensors = list(self.noise_net.parameters()) + list(self.noise_net.buffers())
        key = tuple((t._version, t.data_ptr()) for t in self._sample_tensors)
        if self._sample_key != key:
            self._sample_net = (TracedPerSignature(SamplingUnet1D(self.noise_net, self.cfg.horizon).eval(),
                                                   dynamic_batch=True),
                                TracedPerSignature(self.noise_net))
            self._sample_key = key
        import os

        if os.environ.get("METRICNET_FAST_UNET", "1") == "0":
            return None, self._sample_net[1]
        return self._sample_net

    def _denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, cond: torch.Tensor,
                 counts: list[int]) -> torch.Tensor:
        """The U-Net's output on every row x (B, H, 2) at the one time ``t`` (0-d), row b conditioned on run r's
        context ``ctx[r]`` (``cond`` = the contexts repeated ``counts[r]`` times)."""
        form, plain = self._sampling_unet()
        if form is not None and x.shape[1] == self.cfg.horizon:
            rows = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts)).to(x.device)
            return form(x, t.reshape(1).to(x.device, torch.float32), ctx, rows)
        net = plain if plain is not None else self.noise_net
        return net(x, t.to(x.device).expand(x.shape[0]), cond)

    # --- hooks FlowNav overrides -------------------------------------------------------------------------
    def _extra_tokens(self) -> int:
        return 0

    def _time_scale(self) -> float:
        return 1.0

    def extra_tokens(self, obs: torch.Tensor) -> torch.Tensor | None:
        return None

    def _build_sampler(self) -> None:
        from diffusers import DDPMScheduler

        self.scheduler = DDPMScheduler(
            num_train_timesteps=self.cfg.num_steps,
            beta_schedule=self.cfg.beta_schedule,
            clip_sample=True,
            prediction_type="epsilon",
        )

    # --- model --------------------------------------------------------------------------------------------
    def context(self, obs: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs, goal, goal_mask, extra=self.extra_tokens(obs))

    def predict_distance(self, ctx: torch.Tensor) -> torch.Tensor:
        return self.dist_head(ctx).squeeze(-1)

    def generative_loss(self, ctx: torch.Tensor, actions: torch.Tensor, gen: torch.Generator | None):
        """Per-sample epsilon MSE (B,) at random DDPM steps."""
        B = actions.shape[0]
        noise = torch.randn(actions.shape, generator=gen, device=actions.device, dtype=actions.dtype)
        steps = torch.randint(0, self.cfg.num_steps, (B,), generator=gen, device=actions.device)
        noisy = self.scheduler.add_noise(actions, noise, steps)
        pred = self.noise_net(noisy, steps, ctx)
        return ((pred.float() - noise.float()) ** 2).mean(dim=(1, 2))

    def losses(self, batch: dict, gen: torch.Generator | None = None, train: bool = True) -> dict:
        """The training objective on one batch; goal masking drawn from ``gen`` (probability goal_mask_prob)."""
        if "obs_feat" in batch:  # cached-feature policies (models/feature_policy.py)
            obs, goal = batch["obs_feat"], batch["goal_feat"]
        else:
            obs, goal = batch["obs"], batch["goal"]
        B = obs.shape[0]
        if train:
            u = torch.rand(B, generator=gen, device=obs.device)
            goal_mask = (u < self.cfg.goal_mask_prob).float()
        else:
            goal_mask = torch.zeros(B, device=obs.device)
        ctx = self.context(obs, goal, goal_mask)
        dist_pred = self.predict_distance(ctx)
        dist_err = (dist_pred.float() - batch["distance"].float()) ** 2
        dist_loss = masked_mean(dist_err, 1.0 - goal_mask)
        k = int(self.cfg.noise_draws) if train else 1
        if k > 1:  # k noise levels per sample, the same context: the mean of their errors
            gen_err = self.generative_loss(ctx.repeat_interleave(k, 0), batch["actions"].repeat_interleave(k, 0),
                                           gen).view(B, k).mean(dim=1)
        else:
            gen_err = self.generative_loss(ctx, batch["actions"], gen)
        action_loss = masked_mean(gen_err, batch["action_mask"])
        a = self.cfg.alpha
        loss = a * dist_loss + (1 - a) * action_loss
        aux_loss = None
        if self.aux_head is not None:  # where the goal is seen and the action is supervised
            pred = self.aux_head(ctx).view(B, self.cfg.horizon, 2)
            err = (pred.float() - batch["actions"].float()).abs().mean(dim=(1, 2))
            aux_loss = masked_mean(err, batch["action_mask"] * (1.0 - goal_mask))
            loss = loss + float(self.cfg.aux_waypoints) * aux_loss
        correct = (torch.round(dist_pred.detach()).clamp(0, self.cfg.max_goal_dist) == batch["distance"].float())
        unmasked = 1.0 - goal_mask
        out = {
            "loss": loss,
            "dist_loss": dist_loss.detach(),
            "action_loss": action_loss.detach(),
            "dist_correct": (correct.float() * unmasked).sum().detach(),
            "dist_count": unmasked.sum().detach(),
        }
        if aux_loss is not None:
            out["aux_loss"] = aux_loss.detach()
        return out

    def forward(self, batch: dict, gen: torch.Generator | None = None, train: bool = True) -> dict:
        """The losses (so DistributedDataParallel can wrap the policy)."""
        return self.losses(batch, gen=gen, train=train)

    # --- sampling -----------------------------------------------------------------------------------------
    def _apply_guidances(
        self, x0: torch.Tensor, spans: list, guidances: list, i: int, n: int, clip: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Every run's guidance on its clean estimate at step i of n: (rows, corrected clean actions of those
        rows), or None when no run's guidance acts.

        x0 (B, H, 2) holds every run's rows (run r: ``spans[r]``); ``guidances[r]`` (or None) is called with run
        r's waypoints of x0 (``models.io.handles``: it returns a correction to subtract, or None). Callbacks that
        have a batched form (``guide_batch``, e.g. ``evaluation.metricnav.BatchGuidance``) are called once per
        form for all the runs that use it, each run keeping its own cost map and parameters; any other callback
        is called run by run."""
        runs = [r for r, g in enumerate(guidances) if g is not None]
        if not runs:
            return None
        dev = x0.device  # the normaliser's device: the rows and corrections come back on it
        x0 = x0.detach().float()
        wp = self.normaliser.actions_to_waypoints(x0)
        corr: list = [None] * len(guidances)
        batched: dict = {}
        for r in runs:
            form = getattr(guidances[r], "guide_batch", None)
            if form is not None:
                batched.setdefault(form, []).append(r)
            else:
                a, b = spans[r]
                with torch.enable_grad():
                    corr[r] = guidances[r](wp[a:b].clone(), i, n)
        for form, rs in batched.items():
            for r, c in zip(rs, form([guidances[r] for r in rs], [wp[spans[r][0]:spans[r][1]] for r in rs], i, n)):
                corr[r] = c
        acted = [r for r in runs if corr[r] is not None]
        if not acted:
            return None
        rows = torch.cat([torch.arange(*spans[r]) for r in acted]).to(dev)
        shift = torch.cat([corr[r].detach().to(dev, wp.dtype) for r in acted])
        corrected = self.normaliser.waypoints_to_actions(wp[rows] - shift)
        corrected = corrected.clamp(-1.0, 1.0) if clip else corrected
        return rows, corrected

    @torch.no_grad()
    def sample_actions(
        self,
        ctx: torch.Tensor,
        num_samples: int,
        guidance: Guidance | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """K clean normalised action sequences (K, H, 2) for one context (1, E) by DDPM.

        At each of the ``num_steps`` reverse steps i = 0..N-1 (i = 0 the noisiest, timestep N-1-i) the noise
        predictor gives the clean estimate x0 (clipped to [-1, 1]); when ``guidance`` is given it is called
        with the waypoints of x0, and the step's posterior mean is recomputed with the corrected x0
        (x_{t-1} += c0_t * (x0' - x0), c0_t the DDPM posterior coefficient of x0; exact at the last step).
        """
        return self.sample_actions_batch(ctx, [int(num_samples)], [guidance], [generator])[0]

    @torch.no_grad()
    def sample_actions_batch(
        self,
        ctx: torch.Tensor,
        counts: list[int],
        guidances: list,
        generators: list,
    ) -> list[torch.Tensor]:
        """``sample_actions`` for R contexts (R, E) in one network call a step: run r draws ``counts[r]``
        samples with its own ``generators[r]`` (its initial noise and every DDPM step's noise) and its own
        ``guidances[r]``, so its samples do not depend on the other runs in the batch (up to the rounding of
        the batched network call). Returns R tensors (counts[r], H, 2)."""
        sched = self.scheduler
        sched.set_timesteps(self.cfg.num_steps)
        dev = ctx.device
        spans, total, cond, x = batch_start(ctx, counts, generators, self.cfg.horizon)
        n = len(sched.timesteps)
        step_all = _vectorised_ddpm(sched)
        for i, t in enumerate(sched.timesteps):
            eps = self._denoise(x, t, ctx, cond, counts).float().cpu()
            xc = x.cpu()
            tt = int(t)
            if step_all:  # one elementwise step over every row, each run's noise from its own generator
                prev, x0 = _ddpm_step(sched, eps, tt, xc, spans, generators)
            else:
                outs = [sched.step(eps[a:b], tt, xc[a:b], generator=g) for (a, b), g in zip(spans, generators)]
                prev = torch.cat([o.prev_sample for o in outs])
                x0 = torch.cat([o.pred_original_sample for o in outs])
            guided = self._apply_guidances(x0.to(dev), spans, guidances, i, n)  # the step runs on the CPU
            if guided is not None:  # the posterior mean from the corrected clean estimate, on the guided rows
                rows, corrected = guided[0].cpu(), guided[1].cpu()
                prev_t = int(sched.previous_timestep(tt))
                a_t = sched.alphas_cumprod[tt]
                a_prev = sched.alphas_cumprod[prev_t] if prev_t >= 0 else torch.tensor(1.0)
                c0 = (a_prev.sqrt() * (1 - a_t / a_prev) / (1 - a_t)).item()
                prev[rows] = prev[rows] + c0 * (corrected - x0[rows])
            x = prev.to(dev)
        x = x.clamp(-1.0, 1.0)
        return [x[a:b] for a, b in spans]

