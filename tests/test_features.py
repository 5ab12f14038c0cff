"""The pretrained Lite0 encoder, the frozen-feature cache, the random-depth refusal and the weighted training mix."""

import json

import numpy as np
import pytest
import torch

from dataset_factory import make_dataset
from metricnet_data.models.encoders.lite0 import build_lite0, lite0_weights_path, load_lite0
from metricnet_data.models.io.weights import WeightsError, sha256_of
from metricnet_data.store.verify import verify_dataset
from metricnet_data.training.datasets import MetricNetDataset, PolicyDataset
from metricnet_data.models.encoders.frame_encoder import FrameEncoder
from metricnet_data.store.dataset import open_dataset
from metricnet_data.store.feature_cache import cache_dir
from metricnet_data.training.features import build_cache
from metricnet_data.training.distributed import Dist
from metricnet_data.training.run_data import epoch_batches
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.loop import train

SIZE = (128, 96)


@pytest.fixture(scope="module")
def encoder():
    return FrameEncoder("lite0", SIZE)


@pytest.fixture(scope="module")
def cached(tmp_path_factory, encoder):
    root = make_dataset(tmp_path_factory.mktemp("feat") / "ds", n_traj=4, frames=24, image_size=(80, 60),
                        test_fraction=0.5)
    build_cache(root, encoder)
    return root


def test_lite0_weights_load_strictly_from_the_wheel(tmp_path):
    net, digest = load_lite0()
    assert digest == sha256_of(lite0_weights_path())
    assert sum(p.numel() for p in net.parameters()) == 4_652_008
    assert not any(p.requires_grad for p in net.parameters())
    x = torch.zeros(1, 3, 224, 224)
    assert net.extract_features(x).shape == (1, 1280, 7, 7)
    # a state dict with one tensor missing is refused, naming it
    state = torch.load(lite0_weights_path(), weights_only=True)
    state.pop("_conv_head.weight")
    torch.save(state, tmp_path / "lite0-missing.pth")
    with pytest.raises(WeightsError, match="_conv_head.weight"):
        load_lite0(tmp_path / "lite0-missing.pth")


def _ulps(a, b) -> float:
    from metricnet_data.models.encoders.runtime import float16_ulps

    return float(float16_ulps(np.asarray(a, np.float32), np.asarray(b, np.float32)).max())


def test_cached_features_equal_on_the_fly_within_one_float16_ulp(cached, encoder):
    """The cache (batches on every core) and the closed loop's frame-by-frame encoding agree within one float16
    ulp per value: a policy trained on the cache sees at deployment the features it was trained on."""
    import cv2

    ds = MetricNetDataset([cached], "all", features=encoder.spec)
    for i in (0, 5, 17):
        k, t, _s, _phi = ds.segment(i)
        jpeg = ds.jpegs(k, [t])[0]
        live = encoder.encode_jpeg(jpeg)
        assert live.dtype == torch.float16 and live.shape == (320, 3, 4)
        assert _ulps(ds[i]["feat"], live) <= 1.0
        # the closed loop's path (an RGB frame), one at a time and batched
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert _ulps(encoder.encode_rgb(rgb), live) <= 1.0
        assert _ulps(encoder.encode_rgbs([rgb, rgb[::-1].copy()])[0], live) <= 1.0
    pol = PolicyDataset([cached], "all", features=encoder.spec, context=4, horizon=8)
    s = pol[3]
    assert s["obs_feat"].shape == (4, 320, 3, 4) and s["goal_feat"].shape == (320, 3, 4)


def test_float16_ulps_counts_steps_of_the_larger_value():
    from metricnet_data.models.encoders.runtime import float16_ulps

    one = np.float32(1.0)
    assert float16_ulps([one], [one]).tolist() == [0.0]
    assert float16_ulps([one], [one + np.float32(2.0 ** -10)]).tolist() == [1.0]  # the next float16 above 1
    assert float16_ulps([8.0], [8.0 + 3 * 2.0 ** -7]).tolist() == [3.0]  # float16's step at 8 is 2^-7
    # near zero the step is that of the floor 1/4 (2^-12), not float16's subnormal 2^-24
    assert float16_ulps([0.0], [2.0 ** -12]).tolist() == [1.0]
    assert float16_ulps([0.3125], [0.3125 + 2.0 ** -11]).tolist() == [2.0]  # above the floor: its own step, 2^-12
    assert float16_ulps([1e-7], [-1e-7]).max() < 1.0
    with pytest.raises(ValueError, match="shapes"):
        float16_ulps(np.zeros(2), np.zeros(3))


@pytest.mark.parametrize("layer", ["trunk", "stride16"])
def test_the_runtime_matches_torch_eager_within_one_float16_ulp(monkeypatch, layer):
    """The inference runtime (ONNX Runtime) against the frozen module in torch eager, on frames it was not checked
    with: within one float16 ulp per value; a frame's features do not depend on the batch it is encoded in. The
    torch fallback (``METRICNET_ENCODER_RUNTIME=torch``) runs traced and gives the eager bits."""
    from metricnet_data.models.encoders.frame_encoder import _Trunk
    from metricnet_data.models.encoders.lite0 import normalise_lite0
    from metricnet_data.models.encoders.runtime import OnnxRuntime, TorchRuntime

    enc = FrameEncoder("lite0", SIZE, layer=layer)
    assert isinstance(enc.runtime, OnnxRuntime)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:96, 0:128]
    frames = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(3)]
    frames.append(np.full((96, 128, 3), 17, np.uint8))
    frames.append(np.stack([xx * 2, yy * 2, (xx + yy) % 256], -1).astype(np.uint8))
    eager = _Trunk(enc.net, layer).eval()
    torch.set_num_threads(1)
    with torch.no_grad():
        ref = [eager(normalise_lite0(torch.from_numpy(f.transpose(2, 0, 1).copy())[None]))[0] for f in frames]
    live = [enc.encode_rgb(f) for f in frames]
    batched = enc.encode_rgbs(frames)
    for r, v, b in zip(ref, live, batched):
        assert _ulps(v, r) <= 1.0
        assert _ulps(b, v) <= 1.0
    # many frames: runtime calls of at most batch_frames() each (the runtime's memory follows the call), the same
    # bits as one frame at a time
    calls = []
    run = enc.runtime.run
    monkeypatch.setattr(enc.runtime, "run", lambda x: calls.append(len(x)) or run(x))
    many = frames * 15
    chunked = enc.encode_rgbs(many)
    assert sum(calls) == len(many) and max(calls) <= enc.batch_frames() < len(many)
    assert torch.equal(chunked, torch.cat([batched] * 15))
    calls.clear()
    maps = enc.encode_rgbs_float32(many)  # the float32 maps a continuation takes: the same bounded calls
    assert sum(calls) == len(many) and max(calls) <= enc.batch_frames()
    assert np.array_equal(maps.astype(np.float16), chunked.numpy())
    assert torch.equal(enc.encode_rgbs([]), torch.zeros((0, enc.spec.channels, *enc.spec.grid()), dtype=torch.float16))
    monkeypatch.setenv("METRICNET_ENCODER_RUNTIME", "torch")
    fallback = FrameEncoder("lite0", SIZE, layer=layer)
    assert isinstance(fallback.runtime, TorchRuntime)
    got = [fallback.encode_rgb(f) for f in frames]
    assert [v is not False for v in fallback.runtime._fn._traced.values()] == [True]  # one signature, traced
    for r, g in zip(ref, got):
        assert torch.equal(g, r.to(torch.float16))


def test_a_missing_or_failing_runtime_falls_back_to_torch_with_one_note(monkeypatch, capsys):
    """Without onnxruntime (or openvino) the encoder runs in torch, saying so once; a runtime whose output leaves
    the tolerance is refused the same way; an unknown METRICNET_ENCODER_RUNTIME names the choices."""
    from metricnet_data.models.encoders import runtime as rt

    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.ReLU6()).eval()
    monkeypatch.setattr(rt, "_NOTED", set())
    monkeypatch.setattr(rt, "_installed", lambda name: False)
    r = rt.make_runtime(net, (32, 32))
    r2 = rt.make_runtime(net, (32, 32))
    assert isinstance(r, rt.TorchRuntime) and isinstance(r2, rt.TorchRuntime)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "onnxruntime is not installed" in err and "torch" in err
    monkeypatch.setattr(rt, "_installed", lambda name: name == "onnxruntime")

    class Off(rt.OnnxRuntime):
        def run(self, x):
            return super().run(x) + 0.5

    monkeypatch.setattr(rt, "OnnxRuntime", Off)
    r = rt.make_runtime(net, (32, 32))
    assert isinstance(r, rt.TorchRuntime)
    assert "float16 ulps" in capsys.readouterr().err
    monkeypatch.setenv(rt.RUNTIME_ENV, "tensorrt")
    with pytest.raises(ValueError, match="onnxruntime"):
        rt.make_runtime(net, (32, 32))


def test_map_ordered_keeps_the_order_and_bounds_the_lookahead():
    import threading
    import time

    from metricnet_data.models.encoders.runtime import map_ordered

    taken = []

    def items():
        for i in range(40):
            taken.append(i)
            yield i

    def slow(i):
        time.sleep(0.002 * (i % 3))
        return i * i, threading.get_ident()

    out = []
    for v, _tid in map_ordered(slow, items(), 2):
        assert len(taken) - len(out) <= 5  # at most 2 x threads ahead (+ the one in hand)
        out.append(v)
    assert out == [i * i for i in range(40)]

    def bad(i):
        if i == 7:
            raise ValueError("seven")
        return i

    got = []
    with pytest.raises(ValueError, match="seven"):
        for v in map_ordered(bad, range(20), 2):
            got.append(v)
    assert got == list(range(7))


def test_parallel_cache_build_gives_the_same_bytes(cached, encoder, tmp_path):
    """`features --workers 2`: shards encoded in two spawned processes, the same files as one process."""
    import shutil

    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    work = tmp_path / "par"
    shutil.copytree(cached, work, ignore=shutil.ignore_patterns("features"))
    res = CliRunner().invoke(app, ["features", str(work), "--workers", "2"])
    assert res.exit_code == 0, res.output
    one, two = cache_dir(cached, encoder.spec), cache_dir(work, encoder.spec)
    names = sorted(p.name for p in one.glob("part-*"))
    assert len(names) >= 4 and names == sorted(p.name for p in two.glob("part-*"))
    for n in names:
        assert (one / n).read_bytes() == (two / n).read_bytes(), n
    res = CliRunner().invoke(app, ["features", str(work), "--force"])  # the same command again: the same bytes
    assert res.exit_code == 0, res.output
    for n in names:
        assert (one / n).read_bytes() == (two / n).read_bytes(), n


def test_an_undecodable_frame_in_a_cache_build_names_shard_trajectory_and_frame(tmp_path):
    import h5py

    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    from metricnet_data.store.shard_reader import read_poses

    root = make_dataset(tmp_path / "ds", n_traj=3, frames=30, image_size=(80, 60), sources_per_shard=3)
    shard = sorted((root / "shards").glob("*.h5"))[0]
    tids = [tp.traj_id for tp in read_poses(shard, shard.name)]
    assert len(tids) == 3  # the bad frame is in the shard's last trajectory: its rows start after the others'
    with h5py.File(shard, "r+") as f:
        img = f["trajectories"][tids[-1]]["images"]
        raw = img[4].copy()
        raw[2:-2] = 0  # the start and end markers kept (the reader's structural check passes), nothing between
        img[4] = raw
    res = CliRunner().invoke(app, ["features", str(root)])
    assert res.exit_code == 2, res.output
    said = " ".join(res.output.split())  # the console wraps long lines
    assert f"trajectory {tids[-1]}, frame 4: not a decodable JPEG" in said and shard.name in said
    assert "Traceback" not in res.output


def test_cache_is_keyed_resumable_and_verified(cached, encoder, tmp_path):
    d = cache_dir(cached, encoder.spec)
    spec = json.loads((d / "spec.json").read_text())
    assert spec["key"] == d.name and spec["weights_sha256"] == encoder.spec.weights_sha256
    other = FrameEncoder("lite0", (256, 192))
    assert other.spec.key != encoder.spec.key  # another input size is another cache
    records = sorted(d.glob("part-*.json"))
    mtimes = [r.stat().st_mtime_ns for r in records]
    records[0].unlink()  # as if killed before this shard's record
    build_cache(cached, encoder)
    assert [r.stat().st_mtime_ns for r in sorted(d.glob("part-*.json"))][1:] == mtimes[1:]
    assert verify_dataset(cached, decode_images=False).ok
    arr = sorted(d.glob("part-*.npy"))[0]
    raw = bytearray(arr.read_bytes())
    raw[-3] ^= 0xFF
    arr.write_bytes(bytes(raw))
    rep = verify_dataset(cached, decode_images=False)
    assert not rep.ok and any("sha256" in p and arr.name in p for p in rep.problems)
    arr.unlink()
    (d / records[0].name).unlink()
    build_cache(cached, encoder)  # repaired by a rerun
    assert verify_dataset(cached, decode_images=False).ok
    with pytest.raises(Exception, match="feature cache"):
        open_dataset(cached).feature_store(other.spec)


def test_frozen_random_depth_encoder_is_refused(tmp_path):
    from toy_data import ToyScaleDataset

    cfg = resolve_config("scalenet", "scalenet-tiny", {"model": {"image_size": 32, "use_depth": True,
                                                                 "depth": {"pretrain_image_size": 32}},
                                                       "train": {"epochs": 1, "batch_size": 8}})
    data = (ToyScaleDataset(16, 32), None)
    with pytest.raises(ValueError, match="--weights-depth"):
        train("scalenet", [], tmp_path / "run", cfg, datasets=data, say=lambda m: None)
    cfg["model"]["depth"]["allow_random_frozen"] = True  # the explicit override
    train("scalenet", [], tmp_path / "run2", cfg, datasets=data, say=lambda m: None)
    cfg["model"]["use_depth"] = False  # the documented ablation
    train("scalenet", [], tmp_path / "run3", cfg, datasets=data, say=lambda m: None)


def test_training_batches_follow_the_dataset_weights(tmp_path):
    a = make_dataset(tmp_path / "a", n_traj=2, frames=40, image_size=(32, 24), name="a")
    b = make_dataset(tmp_path / "b", n_traj=2, frames=40, image_size=(32, 24), name="b", seed=1)
    ds = MetricNetDataset([a, b], "train", weights=[3.0, 1.0], image_size=32)
    n = len(ds)
    drawn = np.array([i for e in range(20) for bt in epoch_batches(n, 16, 0, e, Dist(), dataset=ds) for i in bt])
    share_a = float(np.mean(ds._seg_root[drawn] == 0))
    assert abs(share_a - 0.75) < 0.03, share_a
    assert abs(ds.root_counts[0] / n - 0.5) < 0.1  # the plain permutation would give about 0.5
    again = [i for bt in epoch_batches(n, 16, 0, 3, Dist(), dataset=ds) for i in bt]
    assert again == [i for bt in epoch_batches(n, 16, 0, 3, Dist(), dataset=ds) for i in bt]
    plain = MetricNetDataset([a, b], "train", image_size=32)
    assert sorted(i for bt in epoch_batches(n, 16, 0, 0, Dist(), dataset=plain) for i in bt) == sorted(
        set(i for bt in epoch_batches(n, 16, 0, 0, Dist(), dataset=plain) for i in bt))


def test_damaged_or_stale_cache_is_refused_naming_the_fix(cached, encoder):
    import shutil

    from metricnet_data.store.layout import DatasetError

    d = cache_dir(cached, encoder.spec)
    work = cached.parent / "copy"
    shutil.copytree(cached, work)
    dw = cache_dir(work, encoder.spec)
    rec = sorted(dw.glob("part-*.json"))[0]
    r = json.loads(rec.read_text())
    r["file"] = "../../manifest.json"  # a record pointing outside the cache folder
    rec.write_text(json.dumps(r))
    with pytest.raises(DatasetError, match="rebuild"):
        open_dataset(work).feature_store(encoder.spec)
    assert any("record" in p for p in verify_dataset(work, decode_images=False).problems)
    build_cache(work, encoder, force=True)  # the fix the messages name
    store = open_dataset(work).feature_store(encoder.spec)
    tid = next(iter(store._where))
    count = store._where[tid][2]
    with pytest.raises(DatasetError, match="not in its"):
        store.frames(tid, [count])  # one past its end would be the next trajectory's first frame
    assert d.is_dir()


def test_an_undecodable_frame_in_training_names_shard_trajectory_and_frame(tmp_path):
    import h5py

    from metricnet_data.store.layout import DatasetError

    root = make_dataset(tmp_path / "ds", n_traj=1, frames=30, image_size=(32, 24))
    ds = MetricNetDataset([root], "all", image_size=32)
    k, t, _s, _phi = ds.segment(0)
    shard = next((root / "shards").glob("*.h5"))
    with h5py.File(shard, "r+") as f:
        img = f["trajectories"][ds.traj_id(k)]["images"]
        raw = img[t].copy()
        raw[len(raw) // 2:] = 0  # markers intact, body garbage
        raw[-2:] = [0xFF, 0xD9]
        img[t] = raw
    with pytest.raises(DatasetError, match=rf"trajectory {ds.traj_id(k)}, frame {t}"):
        ds[0]


def test_the_stride16_layer_caches_a_finer_grid_equal_to_on_the_fly(cached, tmp_path):
    """`features --layer stride16`: Lite0 stopped after stage 5 (112 channels at 1/16), another cache key, the
    closed loop's on-the-fly encoding within one float16 ulp, and a policy that reads it."""
    import cv2

    from metricnet_data.models.nomad.feature_policy import FeatureNoMaD
    from metricnet_data.models.nomad.model import PolicyConfig

    enc16 = FrameEncoder("lite0", SIZE, layer="stride16")
    assert enc16.spec.channels == 112 and enc16.spec.grid() == (6, 8)
    trunk = FrameEncoder("lite0", SIZE)
    assert enc16.spec.key != trunk.spec.key  # a layer is another cache, never a stale one
    out = build_cache(cached, enc16)
    assert out == cache_dir(cached, enc16.spec) and out != cache_dir(cached, trunk.spec)
    ds = MetricNetDataset([cached], "all", features=enc16.spec)
    k, t, _s, _phi = ds.segment(2)
    jpeg = ds.jpegs(k, [t])[0]
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    live = enc16.encode_rgb(rgb)
    assert live.shape == (112, 6, 8) and _ulps(ds[2]["feat"], live) <= 1.0
    # the stride-16 map is the trunk's intermediate: running the rest of the blocks on it gives the trunk
    from metricnet_data.models.encoders.lite0 import lite0_trunk, normalise_lite0

    x = normalise_lite0(torch.from_numpy(np.ascontiguousarray(cv2.resize(rgb, SIZE).transpose(2, 0, 1)))[None])
    y = lite0_trunk(enc16.net, x, "stride16")
    with torch.no_grad():
        for block in enc16.net._blocks[11:]:
            y = block(y)
    assert torch.allclose(y, lite0_trunk(enc16.net, x), atol=1e-5)
    # a policy over the stride-16 cache, with the convolutional goal fusion
    pol = PolicyDataset([cached], "all", features=enc16.spec, context=4, horizon=8)
    s = pol[3]
    assert s["obs_feat"].shape == (4, 112, 6, 8)
    cfg = PolicyConfig.from_dict(dict(encoding=32, num_layers=1, num_heads=2, down_dims=[16, 32], unet_groups=4,
                                      features={"encoder": "lite0", "input_size": list(SIZE), "layer": "stride16",
                                                "goal_fusion": "conv"}))
    model = FeatureNoMaD(cfg)
    ctx = model.context(s["obs_feat"][None].float(), s["goal_feat"][None].float(), torch.zeros(1))
    assert ctx.shape == (1, 32) and torch.isfinite(ctx).all()
    for bad, match in [({"layer": "stride8"}, "stride8"), ({"goal_fusion": "attention"}, "goal_fusion"),
                       ({"layer": "stride16", "head": "train"}, "trunk")]:
        with pytest.raises(ValueError, match=match):
            FeatureNoMaD(PolicyConfig.from_dict(dict(encoding=32, num_layers=1, num_heads=2, down_dims=[16, 32],
                                                     unet_groups=4, features=dict(cfg.features, **bad))))
    with pytest.raises(ValueError, match="stride8"):
        FrameEncoder("lite0", SIZE, layer="stride8")


def test_mirrored_samples_flip_every_frame_and_the_path(cached):
    """`data.mirror`: a mirrored policy sample reads the mirrored cache (frames flipped left-right before encoding,
    equal to encoding the flipped frame within one float16 ulp) and negates the path's lateral axis; its other
    draws are the plain sample's."""
    import cv2

    from metricnet_data.store.layout import DatasetError
    from metricnet_data.training.run_data import build_datasets

    plain = FrameEncoder("lite0", SIZE, layer="stride16")
    mirrored = FrameEncoder.for_spec(plain.spec.mirrored())
    assert mirrored.spec.is_mirrored and not plain.spec.is_mirrored
    assert "mirror" not in plain.spec.preprocessing  # plain keys are what they were before mirroring existed
    assert mirrored.spec.key != plain.spec.key and mirrored.spec.mirrored() == mirrored.spec
    build_cache(cached, plain)
    ds0 = PolicyDataset([cached], "train", features=plain.spec, negative_prob=0.0)
    with pytest.raises(DatasetError, match="features"):  # the mirrored cache is not built yet: the fix is named
        PolicyDataset([cached], "train", features=plain.spec, negative_prob=0.0, mirror=1.0)
    build_cache(cached, mirrored)
    ds1 = PolicyDataset([cached], "train", features=plain.spec, negative_prob=0.0, mirror=1.0)
    for i in (0, 7, 19):
        a, b = ds0[i], ds1[i]
        pa, pb = ds0.plan(i), ds1.plan(i)
        assert pb.mirror and not pa.mirror and (pa.goal_frame, pa.distance) == (pb.goal_frame, pb.distance)
        assert torch.equal(b["waypoints"][:, 0], a["waypoints"][:, 0])
        assert torch.equal(b["waypoints"][:, 1], -a["waypoints"][:, 1])
        assert not torch.equal(b["obs_feat"], a["obs_feat"])
    # the mirrored cache holds the flipped frames' features
    k, t = ds1.plan(7).traj, ds1.plan(7).t
    jpeg = ds1.jpegs(k, [t])[0]
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert _ulps(ds1.feats(k, [t], True)[0], plain.encode_rgb(np.ascontiguousarray(rgb[:, ::-1]))) <= 1.0
    # the lateral range holds both signs, so a mirrored path normalises inside [-1, 1]
    assert ds1.action_stats.min[1] == -ds1.action_stats.max[1]
    assert float(ds1[7]["actions"].abs().max()) <= 1.0 + 1e-6
    # the training set mirrors, the test set does not and normalises as the training set does
    cfg = resolve_config("nomad", "nomad-cpu", {"data": {"mirror": 0.5}})
    train_ds, test_ds = build_datasets("nomad", [str(cached)], cfg, features=plain.spec)
    assert train_ds.mirror == 0.5 and test_ds.mirror == 0.0 and test_ds.action_stats == train_ds.action_stats
    assert 0 < sum(train_ds.plan(i).mirror for i in range(len(train_ds))) < len(train_ds)
    with pytest.raises(ValueError, match="probability"):
        PolicyDataset([cached], "train", features=plain.spec, mirror=1.5)


def test_mirrored_metricnet_samples_keep_the_scale(cached):
    """`data.mirror` on MetricNet: the mirrored trunk cache, the path's y negated, the same phi; the test split is
    never mirrored, and the draw is deterministic in (seed, epoch, sample)."""
    from metricnet_data.training.run_data import build_datasets

    plain = FrameEncoder("lite0", SIZE)
    build_cache(cached, plain)
    build_cache(cached, FrameEncoder.for_spec(plain.spec.mirrored()))
    ds0 = MetricNetDataset([cached], "train", features=plain.spec)
    ds1 = MetricNetDataset([cached], "train", features=plain.spec, mirror=1.0)
    for i in (0, 5, 11):
        a, b = ds0[i], ds1[i]
        assert torch.equal(b["phi"], a["phi"]) and torch.equal(b["waypoints"][:, 0], a["waypoints"][:, 0])
        assert torch.equal(b["waypoints"][:, 1], -a["waypoints"][:, 1])
        k, t, _, _ = ds1.segment(i)
        assert torch.equal(b["feat"], ds1.feats(k, [t], True)[0]) and not torch.equal(b["feat"], a["feat"])
    cfg = resolve_config("scalenet", "scalenet-cpu", {"data": {"mirror": 0.5}})
    train_ds, test_ds = build_datasets("scalenet", [str(cached)], cfg, features=plain.spec)
    assert train_ds.mirror == 0.5 and test_ds.mirror == 0.0
    draws = [train_ds.mirrored(i) for i in range(len(train_ds))]
    assert 0 < sum(draws) < len(draws) and draws == [train_ds.mirrored(i) for i in range(len(train_ds))]
    train_ds.epoch = 1
    assert draws != [train_ds.mirrored(i) for i in range(len(train_ds))]


def test_features_cli_caches_the_layer_and_the_mirror(cached):
    """The README's `metricnet-data features DATASET --layer stride16 --mirror`: both caches, each verified."""
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    r = CliRunner().invoke(app, ["features", str(cached), "--layer", "stride16", "--mirror"])
    assert r.exit_code == 0, r.output
    plain = FrameEncoder("lite0", SIZE, layer="stride16").spec
    for spec in (plain, plain.mirrored()):
        d = cache_dir(cached, spec)
        assert json.loads((d / "spec.json").read_text())["key"] == spec.key
    assert "mirrored features" in r.output
    assert verify_dataset(cached, decode_images=False).ok
    r = CliRunner().invoke(app, ["features", str(cached), "--layer", "stride8"])
    assert r.exit_code != 0 and "stride8" in r.output and "Traceback" not in r.output


def test_metricnet_fine_tunes_lite0s_last_stages_on_the_stride16_cache(cached, tmp_path):
    """`model.features.layer: stride16` for MetricNet: the cached stride-16 map goes through Lite0's stages 6-7 and
    head, trained from the pretrained values. At initialisation the tokens are exactly those of the trunk recipe
    (the same network, cut elsewhere); the blocks train; a trained checkpoint loads and predicts from a frame."""
    from metricnet_data.models.io.handles import load_metricnet
    from metricnet_data.models.encoders.lite0 import Lite0Head
    from metricnet_data.models.metricnet.model import MetricNet

    net, _ = load_lite0()
    enc16, trunk = FrameEncoder("lite0", SIZE, layer="stride16"), FrameEncoder("lite0", SIZE)
    rgb = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    top, head = Lite0Head(net, "stride16").eval(), Lite0Head(net).eval()
    assert len(top.blocks) == 5 and len(head.blocks) == 0
    assert set(head.state_dict()) == {k for k in top.state_dict() if not k.startswith("blocks.")}  # old checkpoints
    with torch.no_grad():
        a = top(enc16.encode_rgb(rgb)[None].float())
        b = head(trunk.encode_rgb(rgb)[None].float())
    assert a.shape == (1, 1280, 3, 4) and torch.allclose(a, b, atol=2e-3, rtol=2e-2)  # the caches hold float16
    from metricnet_data.training.model_setup import load_pretrained

    for layer, blocks in [("stride16", 5), ("stage6", 1)]:
        m = MetricNet(dict(d_model=32, num_layers=1, num_heads=2, ff_dim=64, use_depth=False, loss="log_mse",
                           features={"encoder": "lite0", "input_size": list(SIZE), "layer": layer}))
        assert m.cfg.image_tokens == 12 and len(m.feature_head.blocks) == blocks
        assert all(q.requires_grad for q in m.feature_head.blocks.parameters())
        load_pretrained(m, "scalenet", None, None, say=lambda *_: None)  # what `train` does: the pretrained start
        want = Lite0Head(net, layer).state_dict()
        assert all(torch.equal(v, want[k]) for k, v in m.feature_head.state_dict().items())
        enc = FrameEncoder("lite0", SIZE, layer=layer)
        with torch.no_grad():
            tok = m.feature_head.eval()(enc.encode_rgb(rgb)[None].float())
        assert torch.allclose(tok, b, atol=2e-3, rtol=2e-2)
    cfg = resolve_config("scalenet", "scalenet-cpu", {
        "train": {"epochs": 1, "batch_size": 16}, "model": {"d_model": 32, "ff_dim": 64, "features": {"layer": "stride16"}}})
    run = tmp_path / "run"
    train("scalenet", [str(cached)], str(run), cfg, say=lambda *_: None)
    h = load_metricnet(run)
    assert h.meta["features"]["layer"] == "stride16"
    start = Lite0Head(net, "stride16").state_dict()
    moved = h.model.feature_head.state_dict()
    assert not torch.equal(start["blocks.0._expand_conv.weight"], moved["blocks.0._expand_conv.weight"])
    wp = np.cumsum(np.tile([[1.0, 0.0]], (8, 1)), 0)[None]
    phi = h.predict(rgb, wp)
    assert phi.shape == (1,) and np.isfinite(phi).all() and phi[0] > 0


def test_a_full_disk_while_writing_features_names_the_shard_and_a_rerun_resumes(cached, encoder, tmp_path,
                                                                                  monkeypatch):
    """The writer thread's OSError reaches the user as one sentence naming the shard and the cache folder; the
    shards written before it keep their records and a rerun writes the same bytes as a clean build."""
    import errno
    import shutil

    from metricnet_data.store.layout import DatasetError
    from metricnet_data.training import features as features_mod

    work = tmp_path / "disk"
    shutil.copytree(cached, work, ignore=shutil.ignore_patterns("features"))
    real_save, calls = np.save, []

    def save(f, arr, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(f, arr, **kw)

    monkeypatch.setattr(features_mod.np, "save", save)
    with pytest.raises(DatasetError, match="writing the features of .*part-00001.h5 failed \\(No space left on "
                                           "device\\); the shards cached before it are kept"):
        build_cache(work, encoder)
    d = cache_dir(work, encoder.spec)
    assert (d / "part-00000.json").exists() and not (d / "part-00001.json").exists()
    assert not list(d.glob("*.tmp*"))
    monkeypatch.setattr(features_mod.np, "save", real_save)
    build_cache(work, encoder)
    one = cache_dir(cached, encoder.spec)
    for p in sorted(one.glob("part-*.npy")):
        assert (d / p.name).read_bytes() == p.read_bytes(), p.name
