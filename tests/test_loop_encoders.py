"""The closed loop's per-step encoders: the trunk continued from the stride-16 maps, the memo shared by several
policies, and frame keys remembered per array."""

import numpy as np
import pytest
import torch

from metricnet_data.models.encoders.frame_encoder import FrameEncoder
from metricnet_data.models.io import handles

SIZE = (128, 96)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def s16():
    return FrameEncoder("lite0", SIZE, layer="stride16")


@pytest.fixture(scope="module")
def trunk():
    return FrameEncoder("lite0", SIZE, layer="trunk")


class _Counting:
    """Counts the frames an encoder's runtime is asked to encode."""

    def __init__(self, ff: "handles._FeatureFrames", monkeypatch):
        self.frames = 0
        enc = ff.encoder
        for name in ("encode_rgbs", "encode_rgbs_float32"):
            orig = getattr(enc, name)

            def counted(frames, _orig=orig):
                self.frames += len(frames)
                return _orig(frames)

            monkeypatch.setattr(enc, name, counted)


def test_the_trunk_continues_from_stride16_maps_bit_for_bit(s16, trunk):
    """Lite0's blocks 11-15 run on the stride-16 encoder's float32 maps give the trunk encoder's features exactly
    (ONNX Runtime), so a frame both encoders need runs the first 11 blocks once. No continuation runs backwards,
    across mirroring or onto itself."""
    cont = trunk.continuation(s16)
    assert cont is not None
    frames = _frames(5, 3)
    assert np.array_equal(cont.run(s16.encode_rgbs_float32(frames)), trunk.encode_rgbs(frames).numpy())
    assert np.array_equal(s16.encode_rgbs_float32(frames).astype(np.float16), s16.encode_rgbs(frames).numpy())
    assert s16.continuation(trunk) is None
    assert trunk.continuation(trunk) is None
    assert FrameEncoder("lite0", SIZE, layer="trunk", mirror=True).continuation(s16) is None
    assert cont.run(np.zeros((0, 112, 6, 8), np.float32)).shape == (0, 320, 3, 4)


def _pair(s16, trunk, monkeypatch):
    """A stride-16 and a trunk ``_FeatureFrames`` linked as ``_feature_frames`` links them."""
    a = handles._FeatureFrames(s16.spec.to_dict(), "policy")
    b = handles._FeatureFrames(trunk.spec.to_dict(), "metricnet")
    b.link(a)
    return a, b


def test_a_frame_seen_by_the_policy_is_not_encoded_again_for_metricnet(s16, trunk, monkeypatch):
    a, b = _pair(s16, trunk, monkeypatch)
    assert a.keep_maps and len(b.sources) == 1 and not a.sources
    frames = _frames(4, 5)
    pol = a.features(frames)
    ca, cb = _Counting(a, monkeypatch), _Counting(b, monkeypatch)
    got = b.features(frames[:3] + _frames(1, 9))  # three frames the policy saw, one it did not
    assert cb.frames == 1 and ca.frames == 0
    want = trunk.encode_rgbs(frames[:3] + _frames(1, 9))
    assert all(torch.equal(g, w) for g, w in zip(got, want))
    assert all(torch.equal(p, w) for p, w in zip(pol, s16.encode_rgbs(frames)))


def test_the_kept_maps_stay_within_the_memo_budget_and_a_dropped_one_is_encoded_whole(s16, trunk, monkeypatch):
    a, b = _pair(s16, trunk, monkeypatch)
    frames = _frames(6, 11)
    one = s16.encode_rgbs_float32(frames[:1]).nbytes
    monkeypatch.setattr(handles, "MEMO_BYTES", 2 * one)  # room for the maps of two frames
    a.features(frames)
    assert len(a._maps) == 2
    cb = _Counting(b, monkeypatch)
    got = b.features(frames)
    assert cb.frames == 4  # the two frames with maps continued, the other four encoded whole
    assert all(torch.equal(g, w) for g, w in zip(got, trunk.encode_rgbs(frames)))


def test_the_memo_holds_the_frames_of_every_policy_sharing_an_encoder(s16, monkeypatch):
    """Two policies of one feature spec ask in turn each step, each with its own runs' frames: the second step
    encodes nothing (an LRU memo sized for one call's frames evicted the other policy's and encoded them again)."""
    ff = handles._FeatureFrames(s16.spec.to_dict(), "policy")
    first, second = _frames(20, 1), _frames(20, 2)
    ff.features(first)
    ff.features(second)
    c = _Counting(ff, monkeypatch)
    again = ff.features(first) + ff.features(second)
    assert c.frames == 0
    assert all(torch.equal(g, w) for g, w in zip(again, s16.encode_rgbs(first + second)))


def test_frame_keys_follow_the_content(s16):
    """A key is remembered per array but always the content's: an array changed in place gets the new content's
    key and features; equal pixels in another array give the same key."""
    keys = handles._FrameKeys()
    f = _frames(1, 4)[0]
    k = keys(f)
    assert keys(f) == k == keys(f.copy()) == handles._FrameKeys.digest(f.tobytes(), f.shape)
    f[10, 20, 1] ^= 1
    assert keys(f) != k and keys(f) == handles._FrameKeys.digest(f.tobytes(), f.shape)
    assert keys(f.reshape(128, 96, 3)) != keys(f)
    ff = handles._FeatureFrames(s16.spec.to_dict(), "policy")
    before = ff(f)
    f[:] = 255 - f
    assert torch.equal(ff(f), s16.encode_rgb(f)) and not torch.equal(ff(f), before)
    del f
    small = handles._FrameKeys(max_bytes=3 * 96 * 128 * 3)
    kept = _frames(5, 6)
    for g in kept:
        small(g)
    del g
    assert len(small._by_id) == 3 and small._bytes == 3 * 96 * 128 * 3
    while kept:
        kept.pop()
    assert len(small._by_id) == 0 and small._bytes == 0  # entries go with their arrays
