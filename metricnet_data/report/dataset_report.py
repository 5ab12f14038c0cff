"""Report of a dataset: phi_gt per source, strides, cameras, sample frames with their waypoints, top-down paths."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ..core.labels import local_waypoints
from ..store.dataset import open_dataset
from ..store.summary import dataset_stats
from .html import Page
import matplotlib.pyplot as plt  # noqa: E402 (after .html, which selects the Agg backend)


def _project_ground(camera: dict, wp: np.ndarray):
    """Pixels of ground waypoints (x fwd, y left, on the floor) for a known camera model, else None."""
    try:
        from ..sim.camera import Camera

        cam = Camera.from_dict(camera)
    except Exception:  # noqa: BLE001 - real datasets often lack a usable camera model
        return None
    pts = np.concatenate([wp, np.zeros((len(wp), 1))], axis=1)  # on the floor, robot frame
    try:
        uv, ok = cam.project(cam.robot_to_camera(pts))
    except Exception:  # noqa: BLE001
        return None
    uv = np.asarray(uv)
    return uv[np.asarray(ok, dtype=bool)] if ok is not None else uv


def _hfov(camera: dict):
    if camera.get("hfov_deg"):
        return float(camera["hfov_deg"])
    try:
        from ..sim.camera import Camera

        return float(Camera.from_dict(camera).horizontal_fov_deg())
    except Exception:  # noqa: BLE001 - unknown or partial camera description
        return None


def dataset_report(root: str | Path, out: str | Path, samples: int = 6, seed: int = 0) -> Path:
    data = open_dataset(root, any_version=True)
    s = dataset_stats(root)
    segs = data.segments()
    trajs = data.trajectories()
    page = Page(f"Dataset report: {s['name']}", out)
    t = s["totals"]
    page.p(f"{t['trajectories']} trajectories, {t['frames']} frames, {t['segments']} segments in {t['shards']} shards; "
           f"{t['sources_ok']} sources converted, {t['sources_rejected']} rejected; segments excluded: "
           f"{t['excluded_stationary']} stationary, {t['excluded_after_collision']} after a collision.")
    page.table(["dataset", "trajectories", "frames", "km", "hours", "mean step (m)", "segments", "phi mean", "phi median"],
               [[k, d["trajectories"], d["frames"], d["length_km"], d["hours"], d["mean_step_m"], d["segments"],
                 d["phi_gt"]["mean"] or 0.0, d["phi_gt"]["median"] or 0.0] for k, d in s["datasets"].items()])
    if s["rejected"]:
        page.h2("Rejected sources")
        page.table(["source", "reason"], [[r["source"], r["reason"]] for r in s["rejected"]])

    page.h2("Metric scale phi_gt")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for ds, part in segs.groupby("dataset"):
        ax.hist(part["phi_gt"], bins=60, alpha=0.6, label=f"{ds} (n={len(part)})", density=True)
    ax.set_xlabel("phi_gt (m, mean step of the 8-waypoint horizon)")
    ax.set_ylabel("density")
    ax.legend()
    page.figure(fig, "phi_hist", "Distribution of phi_gt per source. A wide spread is what MetricNet must recover; "
                                 "the hand-tuned constant of velocity control (0.05 m) is one value for all of it.")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    counts = segs.groupby(["dataset", "stride"]).size().unstack(0).fillna(0)
    counts.plot.bar(ax=axes[0])
    axes[0].set_ylabel("segments")
    axes[0].set_title("segments per stride")
    if len(segs):
        segs.boxplot(column="phi_gt", by="stride", ax=axes[1], grid=False)
    axes[1].set_title("phi_gt by stride")
    axes[1].set_xlabel("stride (frames)")
    fig.suptitle("")
    page.figure(fig, "strides", "Subsampling: how many segments each stride contributes and how phi_gt grows with it.")

    page.h2("Cameras")
    cams = [json.loads(c or "{}") for c in trajs["camera"]] if len(trajs) else []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    models = pd.Series([c.get("model", "?") for c in cams]).value_counts()
    if len(models):
        models.plot.bar(ax=axes[0])
    axes[0].set_title("camera models (trajectories)")
    heights = [c.get("height_m") for c in cams if c.get("height_m")]
    fov = [f for f in (_hfov(c) for c in cams) if f]
    if heights:
        axes[1].hist(heights, bins=20, alpha=0.7, label="height (m)")
    if fov:
        ax2 = axes[1].twiny()
        ax2.hist(fov, bins=20, alpha=0.4, color="tab:orange", label="hfov (deg)")
        ax2.set_xlabel("horizontal FOV (deg)")
    axes[1].set_xlabel("camera height above the floor (m)")
    axes[1].set_title("camera height / field of view")
    page.figure(fig, "cameras", "Camera models, heights and fields of view recorded per trajectory.")

    page.h2("Sample frames and their future waypoints")
    rng = np.random.default_rng(seed)
    reader = data.reader()
    picks = segs.iloc[rng.choice(len(segs), size=min(samples, len(segs)), replace=False)] if len(segs) else segs
    poses = {}
    for sh in picks["shard"].unique():
        poses.update({(sh, tp.traj_id): tp for tp in data.poses(sh)})
    H = int(s["labels"]["horizon"])
    fig, axes = plt.subplots(len(picks), 3, figsize=(11, 3.0 * max(1, len(picks))), squeeze=False)
    for row, (_, seg) in zip(axes, picks.iterrows()):
        tp = poses[(seg["shard"], seg["traj_id"])]
        img = cv2.imdecode(np.frombuffer(reader.jpeg(seg["shard"], seg["traj_id"], int(seg["t"])), np.uint8), cv2.IMREAD_COLOR)
        wp = local_waypoints(tp.position, tp.yaw, int(seg["t"]), int(seg["stride"]), H)
        row[0].imshow(img[:, :, ::-1])
        uv = _project_ground(tp.camera, wp)
        if uv is not None and len(uv):
            row[0].plot(uv[:, 0], uv[:, 1], "o-", color="yellow", ms=3)
            row[0].set_xlim(0, img.shape[1] - 1)
            row[0].set_ylim(img.shape[0] - 1, 0)
        row[0].set_title(f"{seg['traj_id']} t={seg['t']} s={seg['stride']}", fontsize=8)
        row[0].axis("off")
        full = np.vstack([[0, 0], wp])
        row[1].plot(-full[:, 1], full[:, 0], "o-")
        row[1].set_title(f"metric (m), phi={seg['phi_gt']:.3f}", fontsize=8)
        row[1].set_aspect("equal", adjustable="datalim")
        n = full / seg["phi_gt"]
        row[2].plot(-n[:, 1], n[:, 0], "o-", color="tab:green")
        row[2].set_title("normalised A/phi (mean step 1)", fontsize=8)
        row[2].set_aspect("equal", adjustable="datalim")
    reader.close()
    page.figure(fig, "samples", "Random segments: the current frame (with the waypoints projected on the floor when the "
                                "camera model is known), the 8 future waypoints in metres (robot frame, x up = forward, "
                                "left = left) and the same trajectory normalised to mean step 1, which is what the "
                                "policies predict and MetricNet scales back.")

    page.h2("Top-down trajectories")
    fig, ax = plt.subplots(figsize=(7, 7))
    shown = 0
    for sh in list(trajs["shard"].unique())[:20] if len(trajs) else []:
        for tp in data.poses(sh):
            ax.plot(tp.position[:, 0], tp.position[:, 1], lw=0.8)
            shown += 1
            if shown >= 60:
                break
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    page.figure(fig, "topdown", f"{shown} trajectories in their own world/odometry frames (each source has its own origin).")
    return page.write()
