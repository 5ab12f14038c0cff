"""Inference handles over a trained run folder: the sampling API the evaluation builds on.

``load_policy(run_dir, device="cpu") -> PolicyHandle`` (NoMaD or FlowNav) and
``load_metricnet(run_dir, device="cpu") -> MetricNetHandle`` read ``run_dir/last`` (or a checkpoint folder given
directly), rebuild the model from the checkpoint's ``meta.json`` and load its weights (policies: the EMA weights).
Images are preprocessed exactly as in training, with the sizes the checkpoint records
(``metricnet_data.models.preprocess.preprocess_policy`` / ``preprocess_metricnet``).

Sampling and guidance (``PolicyHandle.sample``):

* the context vector is computed once for the observation; K trajectories are drawn in one batch;
* ``guidance(waypoints, step_index, num_steps)`` is called once per denoising (NoMaD, DDPM) or integration
  (FlowNav, Euler) step, ``step_index = 0 .. num_steps - 1`` in order (0 the noisiest / t = 0, num_steps - 1 the
  last step), with ``waypoints`` a (K, 8, 2) float32 tensor: the model's current estimate of the *clean*
  trajectory in normalised waypoint units (cumulative sum of the unnormalised deltas, current robot frame,
  x forward, y left, mean step ~1). It runs under ``torch.enable_grad()`` on a detached copy, so it may call
  ``waypoints.requires_grad_()`` and differentiate a cost. It returns ``None`` (no change) or a (K, 8, 2)
  correction that is *subtracted* from those waypoints (e.g. ``mu * grad``); the step then proceeds from the
  corrected clean estimate (DDPM: the posterior mean uses the corrected x0; Euler: the velocity points at the
  corrected endpoint). A correction at the last step therefore moves the returned trajectory by exactly
  ``-correction`` (up to the [-1, 1] clipping of the normalised deltas). Choosing the steps to act on (MetricNav:
  the last two) is the callback's business.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from . import checkpoint as ckpt

Guidance = Callable[[torch.Tensor, int, int], "torch.Tensor | None"]


def _preprocessors():
    from ..preprocess import preprocess_metricnet, preprocess_policy

    return preprocess_metricnet, preprocess_policy


_ENCODERS: dict = {}


class _FeatureFrames:
    """Frames -> cached-encoder features for a checkpoint trained on a feature cache (one per process and spec).

    The closed loop passes the same frame in 4 consecutive contexts; each distinct frame is encoded once."""

    def __init__(self, spec: dict, what: str):
        from ..encoders.frame_encoder import FeatureSpec, FrameEncoder

        want = FeatureSpec.from_dict(spec)
        try:
            self.encoder = FrameEncoder.for_spec(want)
        except ValueError as e:
            raise ValueError(f"{what}: its feature encoder cannot be built ({e})") from None
        if self.encoder.spec.key != want.key:
            raise ValueError(
                f"{what}: trained on {want.encoder} features {want.key} (weights sha256 {want.weights_sha256[:12]}...), "
                f"but the installed encoder gives {self.encoder.spec.key} (weights sha256 "
                f"{self.encoder.spec.weights_sha256[:12]}...); install the weights it was trained with")
        from collections import OrderedDict

        self._memo: OrderedDict = OrderedDict()  # least recently used first
        self.capacity = 17

    @staticmethod
    def _key(frame: np.ndarray) -> bytes:
        import hashlib

        return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest() + bytes(
            str(frame.shape), "ascii")

    def _keep(self, key: bytes, f: torch.Tensor) -> torch.Tensor:
        self._memo[key] = f
        while len(self._memo) > self.capacity:
            self._memo.popitem(last=False)
        return f

    def __call__(self, frame: np.ndarray) -> torch.Tensor:
        key = self._key(frame)
        f = self._memo.get(key)
        if f is None:
            return self._keep(key, self.encoder.encode_rgb(frame))
        self._memo.move_to_end(key)
        return f

    def prefetch(self, frames: list[np.ndarray]) -> None:
        """Encode the frames not yet memoised in one runtime call (the memo grows to hold all of ``frames``).
        With ONNX Runtime (its output does not depend on the batch) each feature is the one ``__call__`` gives; the
        torch fallback agrees within its tolerance."""
        self.capacity = max(self.capacity, len(frames) + 1)
        todo: dict = {}
        for f in frames:
            k = self._key(f)
            if k in self._memo:
                self._memo.move_to_end(k)
            elif k not in todo:
                todo[k] = f
        if todo:
            for k, feat in zip(todo, self.encoder.encode_rgbs(list(todo.values()))):
                self._keep(k, feat)


def _feature_frames(meta: dict, what: str) -> "_FeatureFrames | None":
    spec = meta.get("features")
    if not spec:
        return None
    from ..encoders.frame_encoder import FeatureSpec

    try:
        fs = FeatureSpec.from_dict(spec).check()
        k = fs.key  # computed, never the recorded key: an edited spec is another encoder
    except (TypeError, ValueError, AttributeError, OverflowError) as e:
        raise ValueError(f"{what}: meta.json's features entry is not a feature spec ({type(e).__name__}: {e}); "
                         "the checkpoint is damaged") from None
    if k not in _ENCODERS:
        _ENCODERS[k] = _FeatureFrames(spec, what)
    return _ENCODERS[k]


def _check_frame(frame, what: str) -> np.ndarray:
    a = np.asarray(frame)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{what}: expected an RGB uint8 image HxWx3, got dtype {a.dtype} shape {a.shape}")
    return a


@dataclass
class SampleRequest:
    """One run's call of ``PolicyHandle.sample``, for ``PolicyHandle.sample_batch``."""

    context: list
    goal: "np.ndarray | None"
    num_samples: int
    guidance: "Guidance | None" = None
    generator: "torch.Generator | None" = None


@dataclass
class PolicyHandle:
    model: torch.nn.Module
    meta: dict
    device: torch.device
    checkpoint: Path

    @property
    def kind(self) -> str:
        return self.meta["kind"]

    @property
    def context_size(self) -> int:
        return int(self.model.cfg.context)

    @property
    def num_steps(self) -> int:
        return int(self.model.cfg.num_steps)

    @property
    def action_stats(self) -> dict:
        return self.meta.get("action_normalisation", {})

    def _inputs(self, context: list, goal) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        _, prep = _preprocessors()
        size = int(self.meta["preprocessing"]["image_size"])
        if len(context) != self.context_size:
            raise ValueError(f"expected {self.context_size} context frames (oldest first, current last), "
                             f"got {len(context)}")
        enc = _feature_frames(self.meta, str(self.checkpoint))
        if enc is not None:  # a cached-feature policy: the frozen encoder runs here, frame by frame
            obs = torch.stack([enc(_check_frame(f, f"context frame {i}")) for i, f in enumerate(context)])[None]
            if goal is None:
                g, mask = torch.zeros_like(obs[:, -1]), torch.ones(1)
            else:
                g, mask = enc(_check_frame(goal, "goal image"))[None], torch.zeros(1)
            return obs.float().to(self.device), g.float().to(self.device), mask.to(self.device)
        frames = [prep(_check_frame(f, f"context frame {i}"), size) for i, f in enumerate(context)]
        obs = torch.cat(frames, dim=0)[None].to(self.device)
        if goal is None:
            g = torch.zeros(1, 3, size, size, device=self.device)
            mask = torch.ones(1, device=self.device)
        else:
            g = prep(_check_frame(goal, "goal image"), size)[None].to(self.device)
            mask = torch.zeros(1, device=self.device)
        return obs, g, mask

    @torch.no_grad()
    def sample(
        self,
        context: list[np.ndarray],
        goal: np.ndarray | None,
        num_samples: int,
        guidance: Guidance | None = None,
        generator: torch.Generator | None = None,
    ) -> np.ndarray:
        """(K, 8, 2) float32 normalised waypoints; goal None masks the goal (exploration)."""
        obs, g, mask = self._inputs(context, goal)
        ctx = self.model.context(obs, g, mask)
        actions = self.model.sample_actions(ctx, int(num_samples), guidance=guidance, generator=generator)
        wp = self.model.normaliser.actions_to_waypoints(actions.float())
        return wp.cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def sample_batch(self, requests: list[SampleRequest]) -> list[np.ndarray]:
        """``sample`` for several runs at once: one context pass over every run's observation, then every
        denoising step one network call over runs x samples. Each request keeps its own sample count, guidance
        and generator (its noise), so its result is the one ``sample`` gives it alone, up to the float rounding
        of the batched matmuls. Returns one (K_r, 8, 2) float32 array a request, in order."""
        if not requests:
            return []
        enc = _feature_frames(self.meta, str(self.checkpoint))
        if enc is not None:  # every run's new frames through the frozen encoder in one call
            enc.prefetch([_check_frame(f, "context frame") for r in requests for f in r.context]
                         + [_check_frame(r.goal, "goal image") for r in requests if r.goal is not None])
        parts = [self._inputs(r.context, r.goal) for r in requests]
        obs = torch.cat([p[0] for p in parts])
        g = torch.cat([p[1] for p in parts])
        mask = torch.cat([p[2] for p in parts])
        ctx = self.model.context(obs, g, mask)
        acts = self.model.sample_actions_batch(ctx, [int(r.num_samples) for r in requests],
                                               [r.guidance for r in requests], [r.generator for r in requests])
        wp = self.model.normaliser.actions_to_waypoints(torch.cat(acts).float()).cpu().numpy().astype(np.float32)
        out, a = [], 0
        for r in requests:
            out.append(wp[a:a + int(r.num_samples)])
            a += int(r.num_samples)
        return out

    @torch.no_grad()
    def predict_distance(self, context: list[np.ndarray], goal: np.ndarray) -> float:
        """Predicted temporal distance (in frames of the training stride) from the observation to the goal."""
        if goal is None:
            raise ValueError("predict_distance needs a goal image")
        obs, g, mask = self._inputs(context, goal)
        return float(self.model.predict_distance(self.model.context(obs, g, mask))[0])


@dataclass
class PredictRequest:
    """One run's call of ``MetricNetHandle.predict``, for ``MetricNetHandle.predict_batch``."""

    frame: np.ndarray
    waypoints_norm: np.ndarray


@dataclass
class MetricNetHandle:
    model: torch.nn.Module
    meta: dict
    device: torch.device
    checkpoint: Path

    def predict(self, frame: np.ndarray, waypoints_norm: np.ndarray) -> np.ndarray:
        """phi (K,) in metres for K normalised trajectories (any mean step: renormalised to 1) seen from ``frame``."""
        return self.predict_batch([PredictRequest(frame, waypoints_norm)])[0]

    @torch.no_grad()
    def predict_batch(self, requests: list[PredictRequest]) -> list[np.ndarray]:
        """``predict`` for several frames at once: every distinct frame through the image encoder in one call
        (a cached-feature checkpoint: the frozen encoder's runtime, then the trained head, batched over the
        frames), then one transformer pass over every request's trajectories, each row beside its own frame's
        tokens. A single request gives ``predict``'s numbers bit for bit; several agree with their ``predict``
        calls up to the rounding of the batched matmuls. Returns one (K_r,) float32 array a request, in order."""
        from ..metricnet.model import MM_PER_M, renormalise_mean_step_torch

        if not requests:
            return []
        frames = [_check_frame(r.frame, "frame") for r in requests]
        wps = []
        for r in requests:
            wp = torch.as_tensor(np.asarray(r.waypoints_norm, dtype=np.float32))
            if wp.ndim == 2:
                wp = wp[None]
            if wp.ndim != 3 or wp.shape[-1] != 2:
                raise ValueError(f"waypoints_norm: expected (K, H, 2), got {tuple(wp.shape)}")
            wps.append(wp)
        # one encoder row per distinct frame (a run's MetricNav step asks twice about the same frame)
        slot: dict = {}
        rows = [slot.setdefault(_FeatureFrames._key(f), len(slot)) for f in frames]
        distinct = list({_FeatureFrames._key(f): f for f in frames}.values())
        enc = _feature_frames(self.meta, str(self.checkpoint))
        if enc is not None:
            if len(distinct) > 1:
                enc.prefetch(distinct)
            img = torch.stack([enc(f) for f in distinct]).float().to(self.device)
        else:
            prep, _ = _preprocessors()
            size = int(self.meta["preprocessing"]["image_size"])
            img = torch.stack([prep(f, size) for f in distinct]).to(self.device)
        tokens = self.model.frame_tokens(img)
        counts = [int(w.shape[0]) for w in wps]
        if len(distinct) > 1 or len(requests) > 1:
            which = torch.repeat_interleave(torch.as_tensor(rows), torch.as_tensor(counts))
            tokens = tokens[which]
        wp1, _ = renormalise_mean_step_torch(torch.cat(wps))
        mm = self.model.forward_tokens(tokens, wp1.to(self.device))
        phi = (mm.float().cpu().numpy() / MM_PER_M).astype(np.float32)
        return list(np.split(phi, np.cumsum(counts)[:-1]))

    def metric_waypoints(self, frame: np.ndarray, waypoints_norm: np.ndarray) -> np.ndarray:
        """(K, H, 2) metric waypoints: the renormalised trajectories times their predicted phi."""
        from ...core.labels import renormalise_mean_step

        wp1, _ = renormalise_mean_step(np.asarray(waypoints_norm, dtype=np.float64))
        return (wp1 * self.predict(frame, waypoints_norm)[:, None, None]).astype(np.float32)


def _check_sizes(model: torch.nn.Module, shapes: dict, f: Path) -> None:
    """The model ``meta.json`` describes must match the weights file tensor for tensor (both from metadata)."""
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    if want != shapes:
        diff = sorted(k for k in set(want) | set(shapes) if want.get(k) != shapes.get(k))
        k = diff[0]
        raise ckpt.CheckpointError(
            f"{f.parent / 'meta.json'}: the model it describes does not match {f.name} ({len(diff)} tensors differ, "
            f"e.g. {k}: meta.json gives {want.get(k)}, the file holds {shapes.get(k)}); the checkpoint is damaged "
            f"or hand-edited")


def _check_feature_entries(meta: dict, folder: Path) -> None:
    """A cached-feature checkpoint records its features twice: the model section's block (which sizes the model)
    and the full spec (which builds the encoder). Both must be valid and agree, or the checkpoint is refused."""
    from ..encoders.frame_encoder import FeatureSpec, check_feature_config

    model = meta.get("model")
    mf = model.get("features") if isinstance(model, dict) else None
    top = meta.get("features")
    if not mf and not top:
        return
    where = folder / "meta.json"
    if not mf or not top:
        raise ckpt.CheckpointError(f"{where}: {'model.features' if mf else 'features'} without "
                                   f"{'features' if mf else 'model.features'}; the checkpoint is damaged or hand-edited")
    try:
        check_feature_config(mf)
        fs = FeatureSpec.from_dict(top).check()
    except (TypeError, ValueError, AttributeError, OverflowError) as e:
        raise ckpt.CheckpointError(f"{where}: its features entry is not a feature spec ({type(e).__name__}: "
                                   f"{' '.join(str(e).split())[:200]}); the checkpoint is damaged") from None
    a = (fs.encoder, tuple(fs.input_size), fs.layer)
    b = (mf.get("encoder", "lite0"), tuple(mf.get("input_size", (128, 96))), mf.get("layer", "trunk"))
    if a != b:
        raise ckpt.CheckpointError(f"{where}: features gives (encoder, input size, layer) {a}, model.features {b}; "
                                   "the checkpoint is damaged or hand-edited")


def _load(run_dir, device, role: str | None):
    from ..kinds import kind_of_meta

    folder = ckpt.latest_checkpoint(run_dir)
    meta = ckpt.read_meta(folder).to_dict()
    try:
        mk = kind_of_meta(meta)
    except ValueError as e:
        raise ckpt.CheckpointError(f"{folder / 'meta.json'}: {e}") from None
    if role is not None and mk.role != role:
        raise ValueError(f"{folder}: a {mk.name!r} checkpoint, expected {' or '.join(ROLES[role])}")
    _check_feature_entries(meta, folder)
    dev = torch.device(device)
    f = ckpt.weights_file(folder, ema=mk.ema)
    shapes = ckpt.tensor_shapes(f)
    try:  # first on the meta device: sizes are checked against the file before anything is allocated
        with torch.device("meta"):
            probe = mk.build_from_meta(meta)
    except Exception as e:  # noqa: BLE001 - any bad value in meta.json's model section
        raise ckpt.CheckpointError(f"{folder / 'meta.json'}: its model section cannot build a {mk.name} model "
                                   f"({type(e).__name__}: {' '.join(str(e).split())[:200]}); the checkpoint is "
                                   f"damaged") from None
    _check_sizes(probe, shapes, f)
    del probe
    model = mk.build_from_meta(meta)
    state = ckpt.read_weights(folder, ema=mk.ema)
    model.load_state_dict(state, strict=True)
    model.to(dev).eval()
    return model, meta, dev, folder


def _role_kinds() -> dict[str, tuple[str, ...]]:
    from ..kinds import KINDS

    return {r: tuple(n for n, k in KINDS.items() if k.role == r) for r in ("policy", "scale")}


ROLES = _role_kinds()
"""The kind strings of each role (``policy``: the NoMaD family; ``scale``: MetricNet)."""


def load_policy(run_dir: str | Path, device: str = "cpu", fast: bool = True) -> PolicyHandle:
    """``fast``: sample with the U-Net's traced sampling form (``NoMaD.fast_sampling``: eager's numbers within float32
    rounding; ``METRICNET_FAST_UNET=0``: the plain U-Net, traced, bit-identical to eager; ``METRICNET_TRACE=0``: no
    tracing)."""
    model, meta, dev, folder = _load(run_dir, device, "policy")
    if fast and hasattr(model, "fast_sampling"):
        model.fast_sampling()
    return PolicyHandle(model, meta, dev, folder)


def load_metricnet(run_dir: str | Path, device: str = "cpu") -> MetricNetHandle:
    model, meta, dev, folder = _load(run_dir, device, "scale")
    return MetricNetHandle(model, meta, dev, folder)


def load_handle(run_dir: str | Path, device: str = "cpu") -> "PolicyHandle | MetricNetHandle":
    """The handle of whatever kind the run folder holds (a policy's or MetricNet's)."""
    model, meta, dev, folder = _load(run_dir, device, None)
    from ..kinds import kind_of_meta

    return HANDLES[kind_of_meta(meta).role](model, meta, dev, folder)


HANDLES = {"policy": PolicyHandle, "scale": MetricNetHandle}
"""The load handle of each role."""
