"""What every reader shares: the frame policy and motion config from the pipeline, camera and attributes."""

from __future__ import annotations

import json

import numpy as np

from .jpeg import FramePolicy
from .motion import Cleaned, MotionConfig, mean_step


def dataset_name(cfg: dict) -> str:
    return str(cfg.get("dataset") or cfg.get("name") or "dataset")


def card(cfg: dict) -> dict:
    return dict(cfg.get("card") or {})


def frame_policy(cfg: dict) -> FramePolicy:
    return FramePolicy(cfg.get("images"))


def motion_config(cfg: dict) -> MotionConfig:
    return MotionConfig.from_dict(cfg.get("motion"))


def camera_for(cfg: dict, policy: FramePolicy, size: tuple[int, int] | None) -> dict:
    """The camera record: the card's description plus the measured (and, after the policy, stored) size."""
    cam = dict(card(cfg).get("camera") or {})
    if size:
        cam["source_width"], cam["source_height"] = int(size[0]), int(size[1])
        cam["width"], cam["height"] = policy.output_size(*size)
    cam["processing"] = policy.describe()
    return cam


def trajectory_attrs(cfg: dict, position: np.ndarray, cleaned: Cleaned, extra: dict | None = None) -> dict:
    """Attributes kept on every trajectory: measured vs hand-typed spacing, cleaning notes, warnings."""
    hand = card(cfg).get("metric_waypoint_spacing")
    attrs = {
        "measured_spacing_m": mean_step(position),
        "cleaning": json.dumps(cleaned.notes(), sort_keys=True),
    }
    if hand is not None:
        attrs["metric_waypoint_spacing_hand"] = float(hand)
    if cleaned.warning:
        attrs["warning"] = cleaned.warning
    attrs.update(extra or {})
    return attrs
