"""The policy factory: a recipe's ``kind`` and ``model`` section to a NoMaD, FlowNav or cached-feature variant.

It lives apart from ``nomad.py`` so that NoMaD (the base) never imports its subclasses: ``flownav.py`` and
``feature_policy.py`` import ``nomad.py``, and only this module imports all three.
"""

from __future__ import annotations

from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from .model import NoMaD, PolicyConfig


def build_policy(kind: str, cfg: dict | PolicyConfig, delta_min=NOMAD_DELTA_MIN, delta_max=NOMAD_DELTA_MAX) -> NoMaD:
    features = (cfg.features if isinstance(cfg, PolicyConfig) else (cfg or {}).get("features"))
    if features and kind in ("nomad", "flownav"):
        from .feature_policy import FeatureFlowNav, FeatureNoMaD

        return (FeatureNoMaD if kind == "nomad" else FeatureFlowNav)(cfg, delta_min, delta_max)
    if kind == "nomad":
        return NoMaD(cfg, delta_min, delta_max)
    if kind == "flownav":
        from .flownav import FlowNav

        return FlowNav(cfg, delta_min, delta_max)
    raise ValueError(f"unknown policy kind {kind!r} (nomad, flownav)")
