"""The model kinds: what the code needs to know about one kind of model, in one record.

A kind is named by the string a run folder's ``meta.json`` records and the command line takes (``scalenet`` is
MetricNet, ``nomad`` NoMaD, ``flownav`` FlowNav). Its record brings

- ``config``: the typed model configuration (``from_dict`` validates a recipe's ``model:`` section);
- ``build(model_cfg, action_stats)``: the network (the cached-feature variants of the policies included);
- ``loss(net, model, batch, gen, train, waypoint_noise)``: the training loss and its logged parts;
- ``preprocessing(mcfg)``: the checkpoint's preprocessing record (the function that prepares the inputs and the
  sizes the model config fixes);
- ``meta_fields(action_stats)``: the kind's own checkpoint-meta fields;
- ``ema``: trained with an exponential moving average, whose weights inference loads;
- ``role``: ``policy`` or ``scale``, which picks the load handle (``models.io.handles.load_handle``).

The released MetricNet architecture (``import scalenet``) is a variant of ``scalenet`` selected by the meta's
``architecture`` field: :func:`kind_of_meta` returns its record. The training side of each kind (its datasets,
test metrics, pretrained encoders) is in :mod:`metricnet_data.training.kinds`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from .metricnet.model import MetricNet, MetricNetConfig
from .metricnet.released_arch import RELEASED_METRICNET, ReleasedMetricNet, ReleasedMetricNetConfig
from .nomad.feature_policy import FeatureFlowNav, FeatureNoMaD
from .nomad.flownav import FlowNav
from .nomad.model import NoMaD, PolicyConfig
from .preprocess import PREPROCESS_CONFIG

PREPROCESS_MODULE = "metricnet_data.models.preprocess"
ACTION_MAPPING = "actions = (delta - min) / (max - min) * 2 - 1 per axis; waypoints = cumsum(delta)"


def fallback_action_stats() -> dict:
    """The NoMaD action statistics a policy is built with when none are given (its original data config)."""
    return {"delta_min": list(NOMAD_DELTA_MIN), "delta_max": list(NOMAD_DELTA_MAX)}


@dataclass(frozen=True)
class ModelKind:
    """One kind of model (see the module docstring). Subclasses fill in the model-specific parts."""

    name: str
    title: str
    role: str
    config: type
    ema: bool
    preprocess_fn: str
    trainable: bool = True
    architecture: str | None = None
    optional_model_keys: tuple[str, ...] = ()  # model settings a recipe may leave at their defaults

    def build(self, model_cfg, action_stats: dict | None = None):
        raise NotImplementedError

    def build_from_meta(self, meta: dict):
        """The network a checkpoint's meta describes (its model section and action statistics)."""
        return self.build(meta["model"], meta.get("action_normalisation") or None)

    def check_config(self, model_cfg: dict) -> None:
        self.config.from_dict(model_cfg)

    def loss(self, net, model, batch: dict, gen, train: bool = True, waypoint_noise: float = 0.0):
        raise NotImplementedError

    def compile(self, model) -> None:
        model.compile()

    def preprocessing(self, mcfg) -> dict:
        return dict(PREPROCESS_CONFIG, function=f"{PREPROCESS_MODULE}.{self.preprocess_fn}",
                    image_size=int(mcfg.image_size))

    def meta_fields(self, action_stats: dict | None) -> dict:
        return {}


@dataclass(frozen=True)
class MetricNetKind(ModelKind):
    """MetricNet: the metric scale phi of a normalised trajectory seen from one frame."""

    def build(self, model_cfg, action_stats: dict | None = None):
        return MetricNet(model_cfg)

    def loss(self, net, model, batch: dict, gen, train: bool = True, waypoint_noise: float = 0.0):
        """MetricNet's loss on phi: cached features or images in, the input waypoints jittered while training
        (``waypoint_noise``: sigma per sample from U(0, waypoint_noise), drawn from the run's generator, so a resumed
        run draws the same), plus ``model.aux_depth`` times the auxiliary depth loss where the model has one."""
        x = batch["feat"] if "feat" in batch else batch["image"]
        wp = batch["waypoints"]
        if train and waypoint_noise > 0:
            sig = torch.rand(wp.shape[0], 1, 1, generator=gen, device=wp.device) * waypoint_noise
            wp = wp + sig * torch.randn(wp.shape, generator=gen, device=wp.device)
        aux_depth = float(getattr(model.cfg, "aux_depth", 0.0) or 0.0)
        if aux_depth and train:
            if "depth_cells" not in batch:
                raise ValueError("model.aux_depth needs depth targets in the training samples "
                                 "(MetricNetDataset(depth_cells=...), which the MetricNet training datasets make)")
            phi, dpred = net(x, wp, return_depth=True)
            dl = model.depth_loss(dpred, batch["depth_cells"], batch["depth_mask"])
            return model.loss(phi, batch["phi"]) + aux_depth * dl, {"depth_loss": float(dl.detach())}
        return model.loss(net(x, wp), batch["phi"]), {}


@dataclass(frozen=True)
class ReleasedMetricNetKind(MetricNetKind):
    """The released MetricNet architecture under its authors' parameter names (imported, not trained here)."""

    def build(self, model_cfg, action_stats: dict | None = None):
        return ReleasedMetricNet(model_cfg)


@dataclass(frozen=True)
class PolicyKind(ModelKind):
    """A goal-conditioned NoMaD-family policy: ``plain`` on images, ``on_features`` on cached encoder features."""

    plain: type = NoMaD
    on_features: type = FeatureNoMaD

    def build(self, model_cfg, action_stats: dict | None = None):
        st = action_stats or fallback_action_stats()
        feats = model_cfg.features if isinstance(model_cfg, PolicyConfig) else (model_cfg or {}).get("features")
        return (self.on_features if feats else self.plain)(model_cfg, st["delta_min"], st["delta_max"])

    def loss(self, net, model, batch: dict, gen, train: bool = True, waypoint_noise: float = 0.0):
        out = net(batch, gen=gen, train=True)
        parts = {"dist_loss": float(out["dist_loss"]), "action_loss": float(out["action_loss"])}
        if "aux_loss" in out:
            parts["aux_loss"] = float(out["aux_loss"])
        return out["loss"], parts

    def compile(self, model) -> None:
        model.encoder.compile()
        model.noise_net.compile()

    def preprocessing(self, mcfg) -> dict:
        d = super().preprocessing(mcfg)
        d["context"] = int(mcfg.context)
        d["obs_layout"] = "context frames oldest first stacked on channels (3*context, S, S)"
        if self.plain is FlowNav:
            d["depth_image_size"] = int(mcfg.depth_image_size)
        return d

    def meta_fields(self, action_stats: dict | None) -> dict:
        return {} if action_stats is None else {"action_normalisation": dict(action_stats, mapping=ACTION_MAPPING)}


KINDS: dict[str, ModelKind] = {
    "scalenet": MetricNetKind("scalenet", "MetricNet", "scale", MetricNetConfig, ema=False,
                              preprocess_fn="preprocess_metricnet", optional_model_keys=("aux_depth",)),
    "nomad": PolicyKind("nomad", "NoMaD", "policy", PolicyConfig, ema=True, preprocess_fn="preprocess_policy",
                        optional_model_keys=("noise_draws", "aux_waypoints")),
    "flownav": PolicyKind("flownav", "FlowNav", "policy", PolicyConfig, ema=True, preprocess_fn="preprocess_policy",
                          optional_model_keys=("noise_draws", "aux_waypoints"), plain=FlowNav,
                          on_features=FeatureFlowNav),
}
"""The kinds a recipe trains and a run folder holds, by their kind string."""

ARCHITECTURES: dict[str, ModelKind] = {
    RELEASED_METRICNET: ReleasedMetricNetKind("scalenet", "MetricNet (released architecture)", "scale",
                                              ReleasedMetricNetConfig, ema=False,
                                              preprocess_fn="preprocess_metricnet", trainable=False,
                                              architecture=RELEASED_METRICNET),
}
"""Variants of a kind selected by a checkpoint meta's ``architecture`` field."""

TRAINABLE = tuple(k for k, v in KINDS.items() if v.trainable)


def kind_of(name) -> ModelKind:
    """The record of the kind ``name``; ``ValueError`` naming the known kinds."""
    k = KINDS.get(name) if isinstance(name, str) else None
    if k is None:
        raise ValueError(f"unknown model kind {name!r}; choose one of {', '.join(KINDS)}")
    return k


def kind_of_meta(meta: dict) -> ModelKind:
    """The record of the model a checkpoint meta describes (its ``architecture`` variant where it names one)."""
    arch = meta.get("architecture")
    if arch is not None:
        k = ARCHITECTURES.get(arch) if isinstance(arch, str) else None
        if k is None or k.name != meta.get("kind"):
            raise ValueError(f"unknown model architecture {arch!r} for kind {meta.get('kind')!r}")
        return k
    return kind_of(meta.get("kind"))
