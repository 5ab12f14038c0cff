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

MEMO_BYTES = 64 << 20  # features a _FeatureFrames keeps beyond what its current call needs
KEY_COPY_BYTES = 64 << 20  # frame bytes _FrameKeys keeps to recognise frames it has seen


class _FrameKeys:
    """Content keys of frames (blake2b of the pixels, plus the shape), remembered per array object.

    The closed loop passes each frame in several consecutive steps' contexts and to several models; comparing its
    bytes with a kept copy costs a twentieth of hashing them again. The key stays the content's: an array changed
    in place since (other bytes, another shape or dtype) is hashed anew, and an entry goes with its array (a weak
    reference) or once the copies exceed KEY_COPY_BYTES, oldest first."""

    def __init__(self, max_bytes: int = KEY_COPY_BYTES):
        from collections import OrderedDict

        self._by_id: OrderedDict = OrderedDict()  # id(array) -> (weakref, bytes, shape, dtype, key)
        self._bytes = 0
        self.max_bytes = int(max_bytes)

    @staticmethod
    def digest(data: bytes, shape) -> bytes:
        import hashlib

        return hashlib.blake2b(data, digest_size=16).digest() + bytes(str(tuple(shape)), "ascii")

    def __call__(self, frame: np.ndarray) -> bytes:
        import weakref

        data = np.ascontiguousarray(frame).tobytes()
        i = id(frame)
        e = self._by_id.get(i)
        if e is not None and e[0]() is frame and e[2] == frame.shape and e[3] == frame.dtype and e[1] == data:
            self._by_id.move_to_end(i)
            return e[4]
        key = self.digest(data, frame.shape)
        if e is not None:
            self._drop(i)
        try:
            ref = weakref.ref(frame, lambda r, i=i: self._dead(i, r))
        except TypeError:  # an object without weak references: nothing to remember it by
            return key
        self._by_id[i] = (ref, data, frame.shape, frame.dtype, key)
        self._bytes += len(data)
        while self._bytes > self.max_bytes and len(self._by_id) > 1:
            self._drop(next(iter(self._by_id)))
        return key

    def _drop(self, i: int) -> None:
        e = self._by_id.pop(i, None)
        if e is not None:
            self._bytes -= len(e[1])

    def _dead(self, i: int, ref) -> None:
        e = self._by_id.get(i)
        if e is not None and e[0] is ref:
            self._drop(i)


frame_key = _FrameKeys()


class _FeatureFrames:
    """Frames -> cached-encoder features for a checkpoint trained on a feature cache (one per process and spec).

    The closed loop passes the same frame in 4 consecutive contexts, to every policy of a spec and to MetricNet;
    each distinct frame is encoded once while it is in use. An encoder whose layer continues from another's (the
    trunk after the policies' stride-16 layer, same weights) encodes a frame the other has already encoded from
    the other's float32 maps, Lite0's later blocks only (``FrameEncoder.continuation``: the same bits)."""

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
        self._maps: OrderedDict = OrderedDict()  # float32 maps of recent frames, while another encoder continues
        self.keep_maps = False
        self.sources: list = []  # (_FeatureFrames, Continuation): earlier layers this one continues from

    @staticmethod
    def _key(frame: np.ndarray) -> bytes:
        return frame_key(frame)

    def _keep(self, key: bytes, f: torch.Tensor) -> torch.Tensor:
        self._memo[key] = f
        while len(self._memo) > self.capacity:
            self._memo.popitem(last=False)
        return f

    def _keep_map(self, key: bytes, m: np.ndarray) -> None:
        """Keep a frame's float32 maps for an encoder that continues from them, within MEMO_BYTES (a frame whose
        maps were dropped is encoded whole there: the same bits)."""
        self._maps[key] = m
        self._maps.move_to_end(key)
        keep = min(self.capacity, max(1, MEMO_BYTES // max(1, m.nbytes)))
        while len(self._maps) > keep:
            self._maps.popitem(last=False)

    def link(self, other: "_FeatureFrames") -> None:
        """Continue from ``other``'s maps where its layer is earlier (and the continuation exact), or let it
        continue from ours."""
        for a, b in ((self, other), (other, self)):
            c = a.encoder.continuation(b.encoder)
            if c is not None and all(s is not b for s, _ in a.sources):
                a.sources.append((b, c))
                b.keep_maps = True

    def __call__(self, frame: np.ndarray) -> torch.Tensor:
        return self.features([frame], grow=False)[0]

    def features(self, frames: list[np.ndarray], keys: list | None = None, grow: bool = True) -> list[torch.Tensor]:
        """float16 (C, h, w) features of ``frames`` (``keys``: their ``frame_key``s, when known), in order: the
        ones not memoised encoded in one runtime call. With ``grow`` the memo grows to hold the frames of several
        such calls (every policy sharing this encoder asks in turn each step), within MEMO_BYTES. With ONNX Runtime
        (its output does not depend on the batch) each feature is the one a call with that frame alone gives; the
        torch fallback runs frame by frame."""
        keys = [self._key(f) for f in frames] if keys is None else list(keys)
        if grow:
            per = max(1, self.encoder.spec.channels * int(np.prod(self.encoder.spec.grid())) * 2)
            want = max(17, 8 * (len(frames) + 1))
            self.capacity = max(self.capacity, len(frames) + 1, min(want, MEMO_BYTES // per))
        todo: dict = {}
        for k, f in zip(keys, frames):
            if k in self._memo:
                self._memo.move_to_end(k)
            elif k not in todo:
                todo[k] = f
        if todo:
            for k, feat in zip(todo, self._encode(todo)):
                self._keep(k, torch.from_numpy(feat))
        return [self._memo[k] for k in keys]

    def _encode(self, todo: dict) -> list[np.ndarray]:
        """float16 features of the frames ``todo`` (key -> frame), in its order."""
        out: dict = {}
        for src, cont in self.sources:
            have = [k for k in todo if k not in out and k in src._maps]
            if have:
                out.update(zip(have, cont.run(np.stack([src._maps[k] for k in have]))))
        rest = [k for k in todo if k not in out]
        if rest:
            frames = [todo[k] for k in rest]
            if self.keep_maps:
                maps = self.encoder.encode_rgbs_float32(frames)
                for k, m in zip(rest, maps):
                    self._keep_map(k, m)
                out.update(zip(rest, maps.astype(np.float16)))
            else:
                out.update(zip(rest, self.encoder.encode_rgbs(frames).numpy()))
        return [out[k] for k in todo]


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
        made = _FeatureFrames(spec, what)
        for other in _ENCODERS.values():
            made.link(other)
        _ENCODERS[k] = made
    return _ENCODERS[k]


def _handle_features(handle) -> "_FeatureFrames | None":
    """``_feature_frames`` of a handle's checkpoint, looked up once per handle (every closed-loop step asks)."""
    spec = handle.meta.get("features")
    got = handle.__dict__.get("_features")
    if got is not None and got[0] is spec:
        return got[1]
    enc = _feature_frames(handle.meta, str(handle.checkpoint))
    handle.__dict__["_features"] = (spec, enc)
    return enc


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
        enc = _handle_features(self)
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

    def _feature_inputs(self, enc: _FeatureFrames, requests: list[SampleRequest]):
        """``_inputs`` of a cached-feature policy for several requests: every context frame and goal image of all
        of them through ``enc.features`` in one call (each distinct frame hashed and encoded once)."""
        frames, goals = [], []
        for r in requests:
            if len(r.context) != self.context_size:
                raise ValueError(f"expected {self.context_size} context frames (oldest first, current last), "
                                 f"got {len(r.context)}")
            frames += [_check_frame(f, f"context frame {i}") for i, f in enumerate(r.context)]
            if r.goal is not None:
                goals.append(_check_frame(r.goal, "goal image"))
        feats = enc.features(frames + goals)
        n = self.context_size
        obs = torch.stack(feats[:len(frames)]).unflatten(0, (len(requests), n))
        g, mask, j = [], [], len(frames)
        for i, r in enumerate(requests):
            if r.goal is None:
                g.append(torch.zeros_like(obs[i, -1]))
                mask.append(1.0)
            else:
                g.append(feats[j])
                j += 1
                mask.append(0.0)
        return (obs.float().to(self.device), torch.stack(g).float().to(self.device),
                torch.tensor(mask).to(self.device))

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
        enc = _handle_features(self)
        if enc is not None:  # every run's new frames through the frozen encoder in one call
            obs, g, mask = self._feature_inputs(enc, requests)
        else:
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
        keys = [frame_key(f) for f in frames]
        slot: dict = {}
        rows = [slot.setdefault(k, len(slot)) for k in keys]
        by_key = dict(zip(keys, frames))
        distinct = list(by_key.values())
        enc = _handle_features(self)
        if enc is not None:
            img = torch.stack(enc.features(distinct, list(by_key), grow=len(distinct) > 1)).float().to(self.device)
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
