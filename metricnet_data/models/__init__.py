"""Models: MetricNet (the scale network), NoMaD and FlowNav policies, the 1-D U-Net, weight loading.

The sampling API the evaluation builds on (see :mod:`metricnet_data.models.io.handles` for the exact contract)::

    from metricnet_data.models import load_metricnet, load_policy
    policy = load_policy("runs/nomad")            # NoMaD or FlowNav run folder (or checkpoint folder)
    wps = policy.sample(context_frames, goal_or_None, num_samples=8, guidance=None, generator=None)  # (K, 8, 2)
    d = policy.predict_distance(context_frames, goal)                                                   # float
    scale = load_metricnet("runs/scalenet")
    phi = scale.predict(frame, wps)                                                                     # (K,) m
"""

from .io.handles import MetricNetHandle, PolicyHandle, load_metricnet, load_policy

__all__ = ["MetricNetHandle", "PolicyHandle", "load_metricnet", "load_policy"]
