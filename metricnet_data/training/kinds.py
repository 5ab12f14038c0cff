"""The training side of each model kind (the model side is :mod:`metricnet_data.models.kinds`).

A kind's training record says which dataset class its samples come from and how the recipe sizes it, whether its
actions are normalised by the training split's statistics, whether its run tracks the training-set mean phi (MetricNet's head initialisation and baseline), its test-split metrics, which
of its modules a pretrained encoder file initialises, and whether it can start from another run's weights
(``train.init_from``). The training loop (:mod:`metricnet_data.training.loop`) asks these records and never the kind
string.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..models.kinds import KINDS, ModelKind, kind_of


@dataclass(frozen=True)
class KindTraining:
    """How one kind trains. ``model`` is its model-side record."""

    model: ModelKind
    tracks_phi: bool = False  # the training-set mean phi: head bias, running mean, the mean-phi baseline
    logs_train_parts: bool = False  # the loss parts averaged per epoch into metrics.jsonl (train_<part>)
    fine_tunes: bool = False  # train.init_from: start from another run folder's weights
    random_b0_warning: bool = False  # a B0 image encoder without --weights-effnet is worth a warning
    normalises_actions: bool = False  # actions scaled by the training split's delta min/max (action_normalisation)

    def dataset_args(self, cfg: dict) -> tuple[type, dict]:
        raise NotImplementedError

    def test_kwargs(self, kw: dict) -> dict:
        """The test split's dataset arguments given the training split's."""
        return dict(kw)

    def after_mirrored_train(self, train, kw: dict) -> dict:
        """The dataset arguments once a training split with mirrored samples is built."""
        return kw

    def encoders(self, model):
        """(the B0 image encoder a --weights-effnet file loads into, or None; the depth encoder, or None)."""
        return getattr(model, "image_encoder", None), getattr(model, "depth_encoder", None)

    def evaluate(self, model, ema_model, loader, device, seed: int, train_mean_phi, constant_phi: float, amp_ctx,
                 run: Path) -> dict:
        raise NotImplementedError

    def compile_for_training(self, model, options: dict, restore: list):
        """The network the training loss runs through with ``torch.compile(**options)`` applied to what this kind
        compiles (``train.cpu_compile``); appends to ``restore`` what puts ``model`` back to eager."""
        import torch

        return torch.compile(model, **options)  # a wrapper: the model itself stays eager


@dataclass(frozen=True)
class MetricNetTraining(KindTraining):
    tracks_phi: bool = True
    logs_train_parts: bool = True
    random_b0_warning: bool = True

    def dataset_args(self, cfg: dict) -> tuple[type, dict]:
        from .datasets import MetricNetDataset

        mc = self.model.config.from_dict(cfg["model"])  # validates aux_depth (and the rest) before any data is read
        kw = dict(image_size=int(cfg["model"].get("image_size", 224)))
        if mc.aux_depth > 0:  # the renderer's depth per image cell (training only)
            kw["depth_cells"] = mc.image_grid
        return MetricNetDataset, kw

    def test_kwargs(self, kw: dict) -> dict:
        return {k: v for k, v in kw.items() if k != "depth_cells"}  # phi only

    def evaluate(self, model, ema_model, loader, device, seed: int, train_mean_phi, constant_phi: float, amp_ctx,
                 run: Path) -> dict:
        from .metrics import evaluate_metricnet

        return evaluate_metricnet(model, loader, device, train_mean_phi or 0.0, constant_phi, amp_ctx,
                                 predictions=run / "predictions.csv")


@dataclass(frozen=True)
class PolicyTraining(KindTraining):
    fine_tunes: bool = True
    normalises_actions: bool = True

    def dataset_args(self, cfg: dict) -> tuple[type, dict]:
        from .datasets import PolicyDataset

        m = cfg["model"]
        return PolicyDataset, dict(image_size=int(m.get("image_size", 96)), context=int(m.get("context", 4)),
                                   max_goal_dist=int(m.get("max_goal_dist", 20)))

    def after_mirrored_train(self, train, kw: dict) -> dict:
        return dict(kw, action_stats=train.action_stats)  # the test split normalises as the training split does

    def encoders(self, model):
        return None, getattr(model, "depth_encoder", None)  # a B0 file loads into the GroupNorm observation encoder

    def compile_for_training(self, model, options: dict, restore: list):
        """The context encoder and the U-Net compiled in place (the loss's random draws from the run's generator
        stay eager); the state-dict keys stay those of the model."""
        for m in (model.encoder, model.noise_net):
            m.compile(**options)
            restore.append(lambda m=m: setattr(m, "_compiled_call_impl", None))
        return model

    def evaluate(self, model, ema_model, loader, device, seed: int, train_mean_phi, constant_phi: float, amp_ctx,
                 run: Path) -> dict:
        from .metrics import evaluate_policy

        return evaluate_policy(ema_model, loader, device, seed + 99, amp_ctx)


TRAINING: dict[str, KindTraining] = {
    "scalenet": MetricNetTraining(KINDS["scalenet"]),
    "nomad": PolicyTraining(KINDS["nomad"]),
    "flownav": PolicyTraining(KINDS["flownav"]),
}
"""The training record of every trainable kind, by its kind string."""


def training_of(name) -> KindTraining:
    """The training record of the kind ``name``; ``ValueError`` naming the trainable kinds."""
    kind_of(name)
    t = TRAINING.get(name)
    if t is None:
        raise ValueError(f"model kind {name!r} is not trained here; choose one of {', '.join(TRAINING)}")
    return t
