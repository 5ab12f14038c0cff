"""FlowNav: NoMaD's goal-masked encoder plus one depth token, and conditional flow matching instead of DDPM.

* depth token: a frozen DINOv2 (Depth-Anything-V2's ViT-S encoder by default) on the current frame; its patch
  tokens after the final LayerNorm (of block ``depth_layer``; the last by default) become one extra token, in
  one of two ways (``depth_branch``):

  - ``mean`` (the default): the frame resized to ``depth_image_size``, the mean patch token projected by
    ``depth_proj`` = Linear(hidden -> encoding), the token appended after the goal token, the goal-masked
    average the exact mean of the attended tokens;
  - ``nomad_vint`` (the MetricNet benchmark's FlowNav, utn-air/metricnet ``NoMaD_ViNT`` with
    ``depth.include_depth_encoding``): the ImageNet-normalised frame zero-padded on all sides to
    ``depth_image_size`` (96 -> 98: 7 x 7 patches of 14), the tokens (B, N, hidden) read as (B, hidden, N),
    ``depth_proj`` = [AdaptiveAvgPool1d(depth_pool), Flatten, Linear(hidden * depth_pool -> encoding)] (N = 49
    tokens spread over 64 bins, flattened channel-major), the token placed between the observation tokens and
    the goal token ([obs_1..obs_C, depth, goal]), and a goal-masked row averaged as NoMaD_ViNT does
    (:func:`nomad.goal_masked_context`, ``average="nomad_vint"``: the C + 1 kept tokens times (C + 1) / C, then
    the mean over all C + 2);
* flow matching: x0 ~ N(0, I), x1 = the normalised actions, t ~ U(0, 1), x_t = t x1 + (1 - t) x0; the U-Net
  predicts the velocity x1 - x0 (MSE, masked by ``action_mask``); the loss keeps NoMaD's
  alpha * distance MSE + (1 - alpha) * action term; the U-Net embeds t * ``flow_time_scale`` (100 by default,
  1 in the paper recipe and an imported FlowNav: the original embeds t itself);
* sampling: ``num_steps`` Euler steps from t = 0 to t = 1 (t_i = i / num_steps; the paper recipe's 9 are the
  original's Euler integration over ``torch.linspace(0, 1, 10)``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from ..encoders.backbones import build_dinov2, dinov2_patch_tokens, set_frozen
from .model import Guidance, NoMaD, batch_start


class FlowNav(NoMaD):
    kind = "flownav"

    def __init__(self, cfg=None, delta_min=NOMAD_DELTA_MIN, delta_max=NOMAD_DELTA_MAX):
        super().__init__(cfg, delta_min, delta_max)
        c = self.cfg
        if not c.use_depth:  # no depth token (no depth weights): NoMaD's encoder with flow matching
            self.depth_encoder = None
            self.depth_proj = None
            return
        if c.depth_image_size % c.depth.patch_size:
            raise ValueError(
                f"depth_image_size {c.depth_image_size} is not a multiple of the depth patch size {c.depth.patch_size}"
            )
        if c.depth_layer is not None and c.depth_layer >= c.depth.num_hidden_layers:
            raise ValueError(f"depth_layer {c.depth_layer}: the depth encoder has {c.depth.num_hidden_layers} blocks "
                             f"(0..{c.depth.num_hidden_layers - 1})")
        self.depth_encoder = build_dinov2(c.depth)
        set_frozen(self.depth_encoder, c.depth.frozen)
        if c.depth_branch == "nomad_vint":
            pad = c.depth_image_size - c.image_size
            if pad < 0 or pad % 2:
                raise ValueError(f"depth_branch nomad_vint pads the {c.image_size} px frame equally on all sides to "
                                 f"depth_image_size; {c.depth_image_size} is not {c.image_size} + an even number")
            self.depth_proj = nn.Sequential(
                nn.AdaptiveAvgPool1d(c.depth_pool),
                nn.Flatten(),
                nn.Linear(c.depth.hidden_size * c.depth_pool, c.encoding),
            )
        else:
            self.depth_proj = nn.Linear(c.depth.hidden_size, c.encoding)

    def train(self, mode: bool = True):
        super().train(mode)
        if getattr(self, "depth_encoder", None) is not None and self.cfg.depth.frozen:
            self.depth_encoder.eval()
        return self

    def _extra_tokens(self) -> int:
        return 1 if self.cfg.use_depth else 0

    def _time_scale(self) -> float:
        return float(self.cfg.flow_time_scale)  # 100 (default): t in [0, 1] spread over the embedding's range

    def _build_sampler(self) -> None:
        self.scheduler = None

    def extra_tokens(self, obs: torch.Tensor) -> torch.Tensor | None:
        if self.depth_encoder is None:
            return None
        c = self.cfg
        current = obs[:, -3:]
        s = c.depth_image_size
        if c.depth_branch == "nomad_vint":
            p = (s - current.shape[-1]) // 2
            if p:
                current = F.pad(current, (p, p, p, p), mode="constant", value=0.0)
        elif current.shape[-1] != s:
            current = F.interpolate(current, size=(s, s), mode="bilinear", align_corners=False)
        if c.depth.frozen:
            with torch.no_grad():
                tok = dinov2_patch_tokens(self.depth_encoder, current, c.depth_layer)
        else:
            tok = dinov2_patch_tokens(self.depth_encoder, current, c.depth_layer)
        if c.depth_branch == "nomad_vint":
            return self.depth_proj(tok.float().transpose(1, 2))[:, None, :]
        return self.depth_proj(tok.mean(dim=1))[:, None, :]

    def generative_loss(self, ctx: torch.Tensor, actions: torch.Tensor, gen: torch.Generator | None):
        B = actions.shape[0]
        x0 = torch.randn(actions.shape, generator=gen, device=actions.device, dtype=actions.dtype)
        t = torch.rand((B,), generator=gen, device=actions.device, dtype=actions.dtype)
        xt = t[:, None, None] * actions + (1 - t[:, None, None]) * x0
        v = self.noise_net(xt, t, ctx)
        return ((v.float() - (actions - x0).float()) ** 2).mean(dim=(1, 2))

    @torch.no_grad()
    def sample_actions(
        self,
        ctx: torch.Tensor,
        num_samples: int,
        guidance: Guidance | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """K action sequences by Euler integration of the velocity field, t_i = i / N, i = 0..N-1.

        At step i the clean estimate is x1 = x + (1 - t_i) v; when ``guidance`` is given it is called with the
        waypoints of x1, and the step uses the velocity that points at the corrected x1'
        (x_{i+1} = x + dt v + dt / (1 - t_i) (x1' - x1); exact at the last step).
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
        """``sample_actions`` for R contexts (R, E) in one network call a step, each run with its own sample
        count, initial noise (``generators[r]``) and guidance. Returns R tensors (counts[r], H, 2)."""
        n = self.cfg.num_steps
        dev = ctx.device
        spans, total, cond, x = batch_start(ctx, counts, generators, self.cfg.horizon)
        dt = 1.0 / n
        for i in range(n):
            t = i / n
            v = self._denoise(x, torch.tensor(t, dtype=torch.float32), ctx, cond, counts).float()
            nxt = x + dt * v
            x1 = x + (1 - t) * v
            guided = self._apply_guidances(x1, spans, guidances, i, n, clip=False)
            if guided is not None:  # the velocity that points at the corrected endpoint, on the guided rows
                rows, corrected = guided
                nxt[rows] = nxt[rows] + dt / (1 - t) * (corrected - x1[rows])
            x = nxt
        x = x.clamp(-1.0, 1.0)
        return [x[a:b] for a, b in spans]
