"""The training loaders: MetricNet and policy samples over format-v1 datasets, preprocessing, sampling."""

from __future__ import annotations

import pickle
import shutil

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Subset

from dataset_factory import make_dataset, trajectory_poses
from metricnet_data.core.labels import deltas, integrate_deltas
from metricnet_data.core.normalization import MinMax, from_unit_range
from metricnet_data.store.layout import DatasetError
from metricnet_data.store.shard_reader import ShardReader
from metricnet_data.training.datasets import MetricNetDataset, PolicyDataset, make_weighted_sampler
from metricnet_data.models.preprocess import (IMAGENET_MEAN, IMAGENET_STD, PREPROCESS_CONFIG, crop_box,
                                                crop_resize, decode_jpeg, denormalise, jpeg_size, load_frame, normalise,
                                                preprocess_metricnet, preprocess_policy, reduction_factor)

SEED_A, SEED_B = 0, 1


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("loaders")
    a = make_dataset(base / "alpha", n_traj=4, frames=60, seed=SEED_A, name="alpha", strides=(1, 2),
                     splits=["train", "train", "train", "test"])
    # a 16:9 camera (exercises the 4:3 centre crop), one stride, fewer segments
    b = make_dataset(base / "beta", n_traj=2, frames=40, image_size=(192, 108), seed=SEED_B, name="beta", strides=(1,))
    return [str(a), str(b)]


def _fixture_of(ds, i):
    """(fixture seed, fixture index, frames) of sample i's trajectory."""
    k, t, s, phi = ds.segment(i)
    name, index = ds.traj_id(k).rsplit("_", 1)
    seed, frames = (SEED_A, 60) if name == "alpha" else (SEED_B, 40)
    return seed, int(index), frames


def _expected_labels(ds, i):
    """Waypoints / phi_gt computed by hand from the fixture's own poses."""
    _, t, s, _ = ds.segment(i)
    seed, index, frames = _fixture_of(ds, i)
    pos, yaw = trajectory_poses(index, frames, seed)
    future = pos[t + s * np.arange(1, 9)] - pos[t]
    c, sn = np.cos(yaw[t]), np.sin(yaw[t])
    local = np.stack([c * future[:, 0] + sn * future[:, 1], -sn * future[:, 0] + c * future[:, 1]], 1)
    path = pos[t + s * np.arange(0, 9)]
    phi = np.mean([np.hypot(*(path[j + 1] - path[j])) for j in range(8)])
    return local / phi, phi


# ---- preprocessing -------------------------------------------------------------------------------------------
def _jpeg(img_bgr, q=95):
    return cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()


def test_jpeg_header_and_reduction_choice():
    data = _jpeg(np.full((480, 640, 3), 90, np.uint8))
    assert jpeg_size(data) == (640, 480)
    assert jpeg_size(b"not a jpeg") is None
    assert reduction_factor(640, 480, 224) == 2  # 320x240 still covers 224
    assert reduction_factor(640, 480, 96) == 4  # 160x120
    assert reduction_factor(640, 480, 61) == 4  # 80x60 would be too low
    assert reduction_factor(640, 480, 60) == 8
    assert reduction_factor(1280, 720, 224) == 2  # crop of 640x360 is 480x360
    assert reduction_factor(160, 120, 224) == 1
    assert decode_jpeg(data, 224).shape == (240, 320, 3)
    assert decode_jpeg(data, 96).shape == (120, 160, 3)
    assert decode_jpeg(data, (100, 50), aspect=None).shape == (120, 160, 3)
    assert decode_jpeg(data).shape == (480, 640, 3)


def test_decode_is_rgb_and_crop_is_centred():
    bgr = np.zeros((120, 200, 3), np.uint8)
    bgr[:, :, 2] = 255  # red in OpenCV's BGR
    bgr[:, :20] = (255, 0, 0)  # blue band on the left, cut by the 4:3 crop (160 of 200 columns)
    bgr[:, -20:] = (255, 0, 0)
    rgb = decode_jpeg(_jpeg(bgr))
    assert rgb[60, 100].tolist() == pytest.approx([255, 0, 0], abs=3)
    assert crop_box(200, 120) == (20, 0, 160, 120)
    assert crop_box(120, 120) == (0, 15, 120, 90)
    out = crop_resize(rgb, 96)
    assert out.shape == (96, 96, 3)
    assert out[:, :, 2].mean() < 5  # the blue bands are cropped away (up to JPEG chroma bleeding)
    assert cv2.resize(rgb, (96, 96))[:, :, 2].mean() > 40


def test_normalisation_values_and_round_trip():
    grey = np.full((90, 120, 3), 128, np.uint8)
    x = preprocess_metricnet(grey)
    assert x.shape == (3, 224, 224) and x.dtype == torch.float32
    want = (128 / 255 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    assert x.mean(dim=(1, 2)).numpy() == pytest.approx(want, abs=1e-5)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    assert np.array_equal(denormalise(normalise(img)), img)
    assert torch.equal(normalise(img[:, :, ::-1], bgr=True), normalise(img))
    data = _jpeg(cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 2))
    assert torch.equal(load_frame(data, 96), preprocess_policy(decode_jpeg(data, 96)))
    assert preprocess_policy(img).shape == (3, 96, 96)
    assert PREPROCESS_CONFIG["normalise"]["mean"] == list(IMAGENET_MEAN)


def test_reduced_decode_is_close_to_full_decode():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
    data = _jpeg(img)
    fast = crop_resize(decode_jpeg(data, 224), 224).astype(float)
    full = cv2.resize(cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), 1), cv2.COLOR_BGR2RGB), (224, 224),
                      interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(fast - full).mean() < 3.0  # grey levels


# ---- MetricNet samples ---------------------------------------------------------------------------------------
def test_metricnet_sample_shapes_and_exact_labels(roots):
    ds = MetricNetDataset(roots)
    assert len(ds) == int(ds.root_counts.sum()) and ds.root_counts.tolist()[1] > 0
    x = ds[0]
    assert set(x) == {"image", "waypoints", "phi", "stride", "dataset_index"}
    assert x["image"].shape == (3, 224, 224) and x["image"].dtype == torch.float32
    assert x["waypoints"].shape == (8, 2) and x["waypoints"].dtype == torch.float32
    assert x["phi"].shape == () and x["phi"].dtype == torch.float32
    assert x["stride"].dtype == torch.int64 and x["dataset_index"].dtype == torch.int64
    phis = []
    for i in list(range(0, len(ds), 37)) + [len(ds) - 1]:
        x = ds[i]
        wp, phi = _expected_labels(ds, i)
        assert float(x["phi"]) == pytest.approx(phi, rel=1e-6)
        np.testing.assert_allclose(x["waypoints"].numpy(), wp, atol=1e-5)
        steps = np.linalg.norm(np.diff(np.vstack([[0, 0], x["waypoints"].numpy()]), axis=0), axis=1)
        assert steps.mean() == pytest.approx(1.0, abs=1e-5)  # mean step 1 after normalisation
        assert int(x["stride"]) == ds.segment(i)[2]
        assert int(x["dataset_index"]) == (0 if ds.traj_id(ds.segment(i)[0]).startswith("alpha") else 1)
        phis.append(phi)
    assert np.std(phis) > 0.05 * np.mean(phis)  # the fixture's speed varies
    assert ds.phis.shape == (len(ds),) and ds.phis[7] == pytest.approx(float(ds[7]["phi"]), rel=1e-6)


def test_metricnet_image_is_the_current_frame(roots):
    ds = MetricNetDataset(roots, image_size=160)
    reader = ShardReader(roots[1])
    i = len(ds) - 5  # a beta (16:9) sample
    k, t, s, _ = ds.segment(i)
    shard = ds._shards[ds._traj_shard[k]]
    data = reader.jpeg(shard, ds.traj_id(k), t)
    want = preprocess_metricnet(decode_jpeg(data, 160), 160)
    assert torch.equal(ds[i]["image"], want)
    other = preprocess_metricnet(decode_jpeg(reader.jpeg(shard, ds.traj_id(k), t + 6), 160), 160)
    assert not torch.equal(ds[i]["image"], other)


# ---- policy samples ------------------------------------------------------------------------------------------
def test_policy_sample_shapes_frames_and_actions(roots):
    ds = PolicyDataset(roots, negative_prob=0.0)
    x = ds[10]
    assert x["obs"].shape == (12, 96, 96) and x["goal"].shape == (3, 96, 96)
    for key in ("actions", "waypoints"):
        assert x[key].shape == (8, 2) and x[key].dtype == torch.float32
    assert x["distance"].dtype == torch.int64 and x["action_mask"].dtype == torch.float32
    assert x["goal_is_negative"].dtype == torch.bool and x["phi"].dtype == torch.float32
    p = ds.plan(10)
    k, t, s, _ = ds.segment(10)
    assert p.context_frames == (t - 3 * s, t - 2 * s, t - s, t)
    frames = [decode_jpeg(b, 96) for b in ds.jpegs(k, list(p.context_frames) + [p.goal_frame])]
    for c in range(4):
        assert torch.equal(x["obs"][3 * c : 3 * c + 3], preprocess_policy(frames[c]))
    assert torch.equal(x["goal"], preprocess_policy(frames[4]))
    # normalisation round trip: actions -> deltas -> waypoints
    wp, phi = _expected_labels(ds, 10)
    np.testing.assert_allclose(x["waypoints"].numpy(), wp, atol=1e-5)
    back = from_unit_range(x["actions"].numpy().astype(np.float64), ds.action_stats)
    np.testing.assert_allclose(back, deltas(wp), atol=1e-5)
    np.testing.assert_allclose(integrate_deltas(back), wp, atol=1e-5)


def test_action_stats_merge_the_manifests(roots):
    import json
    from pathlib import Path

    ds = PolicyDataset(roots)
    parts = [MinMax.from_dict(json.loads((Path(r) / "manifest.json").read_text())["label_stats"]["delta"]) for r in roots]
    assert ds.action_stats == parts[0].merge(parts[1])
    assert ds.action_stats_source == "manifest"
    cfg = ds.label_config
    assert cfg["horizon"] == 8 and cfg["context"] == 4 and cfg["action_stats"] == ds.action_stats.to_dict()
    assert [d["name"] for d in cfg["datasets"]] == ["alpha", "beta"] and cfg["preprocess"] == PREPROCESS_CONFIG
    # training statistics handed to a test-split loader
    test = PolicyDataset(roots[:1], split="test", action_stats=ds.action_stats)
    assert test.action_stats == ds.action_stats and test.action_stats_source == "given"
    # positives of training samples stay inside [-1, 1]
    xs = torch.stack([ds[i]["actions"] for i in range(0, len(ds), 23)])
    assert xs.min() >= -1 - 1e-5 and xs.max() <= 1 + 1e-5


def test_goal_distances_negatives_and_action_mask(roots):
    ds = PolicyDataset(roots, negative_prob=0.25, seed=3)
    n_neg = 0
    for i in range(len(ds)):
        p = ds.plan(i)
        k, t, s, _ = ds.segment(i)
        n = int(ds._traj_len[k])
        if p.negative:
            n_neg += 1
            assert p.goal_traj_id != p.traj_id  # another trajectory ...
            assert p.goal_traj_id.split("_")[0] == p.traj_id.split("_")[0]  # ... of the same dataset
            assert 0 <= p.goal_frame < int(ds._traj_len[p.goal_traj])
            assert p.distance == 20 and not p.action_mask
        else:
            assert p.goal_traj_id == p.traj_id and p.goal_frame == t + p.distance * s
            assert 0 <= p.distance <= min(20, (n - 1 - t) // s)
            assert p.action_mask == (4 <= p.distance <= 19)
    assert 0.15 < n_neg / len(ds) < 0.35
    neg = next(i for i in range(len(ds)) if ds.plan(i).negative)
    x = ds[neg]
    assert bool(x["goal_is_negative"]) and float(x["action_mask"]) == 0.0 and int(x["distance"]) == 20
    p = ds.plan(neg)
    data = ds.jpegs(p.goal_traj, [p.goal_frame])[0]
    assert torch.equal(x["goal"], preprocess_policy(decode_jpeg(data, 96)))
    # the default rate is NoMaD's ~1/21 and reaches every distance of the mask range
    dflt = PolicyDataset(roots[:1])
    plans = [dflt.plan(i) for i in range(len(dflt))]
    assert 0.01 < np.mean([p.negative for p in plans]) < 0.1
    assert {p.distance for p in plans if not p.negative} == set(range(0, 21))


def test_samples_are_deterministic_per_epoch(roots):
    a = PolicyDataset(roots, seed=5)
    b = PolicyDataset(roots, seed=5)
    idx = range(0, len(a), 7)
    assert [a.plan(i) for i in idx] == [b.plan(i) for i in idx]
    for key, v in a[3].items():
        assert torch.equal(v, b[3][key]), key
    b.set_epoch(1)
    assert [a.plan(i) for i in idx] != [b.plan(i) for i in idx]
    assert [PolicyDataset(roots, seed=6).plan(i) for i in idx] != [a.plan(i) for i in idx]


def _collect(ds, workers):
    loader = DataLoader(Subset(ds, list(range(0, len(ds), 17))), batch_size=4, num_workers=workers, shuffle=False)
    return [b for b in loader]


def test_dataloader_workers_give_the_same_samples(roots):
    ds = PolicyDataset(roots, negative_prob=0.3)
    ds[0]  # handles opened in the parent must not leak into the workers
    ds.set_epoch(2)
    serial, parallel = _collect(ds, 0), _collect(ds, 2)
    assert len(serial) == len(parallel)
    for x, y in zip(serial, parallel):
        for key in x:
            assert torch.equal(x[key], y[key]), key
    pickle.loads(pickle.dumps(ds))  # spawn-style workers receive a pickled copy
    mn = MetricNetDataset(roots)
    for x, y in zip(_collect(mn, 0)[:3], _collect(mn, 2)[:3]):
        assert all(torch.equal(x[k], y[k]) for k in x)


# ---- sampling, splits, refusals ------------------------------------------------------------------------------
def test_weighted_sampler_respects_dataset_weights(roots):
    ds = MetricNetDataset(roots, weights=[1.0, 3.0])
    counts = ds.root_counts
    assert counts[0] > 3 * counts[1]  # alpha is much bigger, yet drawn a quarter of the time
    sampler = make_weighted_sampler(ds, seed=0, num_samples=20000)
    draws = np.array(list(sampler))
    assert len(draws) == 20000
    share_b = np.mean(ds._seg_root[draws] == 1)
    assert share_b == pytest.approx(0.75, abs=0.02)
    beta = np.flatnonzero(ds._seg_root == 1)
    assert set(draws[ds._seg_root[draws] == 1]) == set(beta)  # uniform within a dataset reaches every sample
    again = make_weighted_sampler(ds, seed=0, num_samples=20000)
    assert np.array_equal(np.array(list(again)), draws)
    assert not np.array_equal(np.array(list(again)), draws)  # the next pass is the next epoch
    again.set_epoch(0)
    assert np.array_equal(np.array(list(again)), draws)
    plain = make_weighted_sampler(MetricNetDataset(roots), seed=0, num_samples=20000)  # no weights: by size
    assert np.mean(ds._seg_root[np.array(list(plain))] == 1) == pytest.approx(counts[1] / counts.sum(), abs=0.02)
    p = ds.sample_weights()
    assert p.sum() == pytest.approx(1.0) and p[ds._seg_root == 1].sum() == pytest.approx(0.75)


def test_splits(roots):
    train = MetricNetDataset(roots[:1], split="train")
    test = MetricNetDataset(roots[:1], split="test")
    both = MetricNetDataset(roots[:1], split="all")
    assert {test.traj_id(test.segment(i)[0]) for i in range(len(test))} == {"alpha_003"}
    assert len(train) + len(test) == len(both)
    with pytest.raises(DatasetError, match="no test segments"):
        MetricNetDataset(roots[1:], split="test")


def test_incomplete_or_mismatched_datasets_are_refused(roots, tmp_path):
    broken = tmp_path / "half_written"
    shutil.copytree(roots[1], broken)
    (broken / "manifest.json").unlink()
    with pytest.raises(DatasetError, match=r"half_written.*manifest\.json.*incomplete"):
        MetricNetDataset([roots[0], str(broken)])
    with pytest.raises(DatasetError, match="no such dataset folder"):
        PolicyDataset([str(tmp_path / "nowhere")])
    with pytest.raises(DatasetError, match="horizon 8.*asks for 5"):
        MetricNetDataset(roots, horizon=5)
    with pytest.raises(DatasetError, match="context"):
        PolicyDataset(roots, context=6)
    with pytest.raises(ValueError, match="weights"):
        MetricNetDataset(roots, weights=[1.0])


def test_shard_reader_bounds_open_files(roots):
    reader = ShardReader(roots[0], max_open=1)
    a = reader.jpeg("part-00000.h5", "alpha_000", 3)
    b = reader.jpeg("part-00001.h5", "alpha_002", 3)
    assert reader.jpeg("part-00000.h5", "alpha_000", 3) == a != b
    assert len(reader._files) == 1
    f = next(iter(reader._files.values()))
    assert f.id.get_mdc_config().max_size == reader.cache_bytes  # the per-file metadata cache is capped
    assert reader.jpegs("part-00000.h5", "alpha_000", [7, 2, 7]) == [reader.jpeg("part-00000.h5", "alpha_000", j)
                                                                     for j in (7, 2, 7)]


def test_uint8_images_normalised_on_device_equal_the_float_samples(roots):
    """What `train` uses: uint8 images from the workers, normalised after the device transfer."""
    from metricnet_data.models.preprocess import normalise_batch

    for cls, keys in ((MetricNetDataset, ("image",)), (PolicyDataset, ("obs", "goal"))):
        f, u = cls(roots), cls(roots, uint8_images=True)
        batch_f = next(iter(DataLoader(Subset(f, range(6)), batch_size=6)))
        batch_u = next(iter(DataLoader(Subset(u, range(6)), batch_size=6)))
        for k in keys:
            assert batch_u[k].dtype == torch.uint8 and batch_u[k].shape == batch_f[k].shape
        normalise_batch(batch_u)
        for k in keys:
            assert batch_u[k].dtype == torch.float32
            assert torch.allclose(batch_u[k], batch_f[k], atol=1e-5)
        assert torch.equal(batch_u["waypoints"], batch_f["waypoints"])
