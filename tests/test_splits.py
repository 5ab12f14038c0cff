"""Splits by group: no scene or recording on both sides; small datasets still get a test split."""

import numpy as np

from metricnet_data.core.splits import assign_group_splits, split_score
from metricnet_data.store.segments import LabelConfig, build_segments
from metricnet_data.store.shard_reader import TrajectoryPoses


def _tp(tid, source, dataset="sim", n=40):
    t = np.arange(n, dtype=np.float64)
    pos = np.stack([0.1 * t, np.zeros(n)], axis=1)
    return TrajectoryPoses(traj_id=tid, shard="part-00000.h5", position=pos, yaw=np.zeros(n), time=t,
                           attrs={"dataset": dataset, "source": source}, target_ok=None)


def test_pieces_of_one_recording_never_straddle_the_split():
    poses = [_tp(f"s{s:02d}_t{k}", f"procedural/scene-{s:04d}") for s in range(30) for k in range(4)]
    poses += [_tp(f"rec{r}_p{p:03d}", f"run{r}.hdf5", dataset="recon") for r in range(10) for p in range(3)]
    df, _ = build_segments(poses, LabelConfig(strides=(1, 2), test_fraction=0.3))
    both = df.groupby(["dataset", "group"])["split"].nunique()
    assert (both == 1).all(), both[both > 1]
    assert set(df["split"]) == {"train", "test"}
    # the per-trajectory rule of old would have split some scenes (the test is not vacuous)
    per_traj = {p.traj_id: split_score(p.traj_id, "sim", 0) < 0.3 for p in poses[:120]}
    scenes = {}
    for tid, t in per_traj.items():
        scenes.setdefault(tid.split("_")[0], set()).add(t)
    assert any(len(v) == 2 for v in scenes.values())


def test_small_dataset_gets_a_nonempty_test_split_deterministically():
    groups = [("sim", f"scene-{i}") for i in range(3)]
    a = assign_group_splits(groups, seed=5, test_fraction=0.01)
    assert sum(v == "test" for v in a.values()) == 1
    assert a == assign_group_splits(list(reversed(groups)), seed=5, test_fraction=0.01)
    one = assign_group_splits([("sim", "only")], seed=5, test_fraction=0.01)
    assert one == {("sim", "only"): "train"}
    assert set(assign_group_splits(groups, seed=5, test_fraction=0.0).values()) == {"train"}
