"""The structural JPEG check ingest runs on every copied frame: it refuses what libjpeg refuses (checked against
OpenCV's decoder on crafted and mutated frames), accepts every process OpenCV writes, and a frame it cannot judge
is still named by the stages that decode (feature cache, training)."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from fixtures_raw import frame_image, jpeg, write_recon
from metricnet_data.core.jpeg import decode, decodes, structure_problem


def _encode(img, *params) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90, *params])[1].tobytes()


def _segments(b: bytes) -> list[tuple[int, int, int]]:
    """(marker, offset, length) of each header segment up to the first scan."""
    out, i = [], 2
    while True:
        m, length = b[i + 1], int.from_bytes(b[i + 2:i + 4], "big")
        out.append((m, i, length))
        if m == 0xDA:
            return out
        i += 2 + length


def _without(b: bytes, marker: int) -> bytes:
    """The frame with every header segment of one marker removed (before the first scan)."""
    keep = bytearray(b[:2])
    for m, i, length in _segments(b):
        if m != marker:
            keep += b[i:i + 2 + length]
    last = _segments(b)[-1]
    return bytes(keep + b[last[1] + 2 + last[2]:])


def _decodes_fully(b: bytes) -> bool:
    return decodes(b) and decode(b, cv2.IMREAD_COLOR) is not None


BGR = frame_image(3, 64, 48)
GOOD = {
    "baseline": _encode(BGR),
    "progressive": _encode(BGR, cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
    "optimised tables": _encode(BGR, cv2.IMWRITE_JPEG_OPTIMIZE, 1),
    "restart intervals": _encode(BGR, cv2.IMWRITE_JPEG_RST_INTERVAL, 1),
    "4:4:4": _encode(BGR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444),
    "grey": _encode(cv2.cvtColor(BGR, cv2.COLOR_BGR2GRAY)),
    "motion-JPEG (no Huffman tables)": _without(_encode(BGR), 0xC4),
    "odd size": _encode(frame_image(1, 37, 23)),
}


@pytest.mark.parametrize("name", sorted(GOOD))
def test_every_process_opencv_writes_passes(name):
    b = GOOD[name]
    assert _decodes_fully(b)
    assert structure_problem(b) is None


def _patched(b: bytes, offset: int, value: int) -> bytes:
    x = bytearray(b)
    x[offset] = value
    return bytes(x)


def _sof(b: bytes) -> int:
    return next(i for m, i, _ in _segments(b) if m == 0xC0)


def _sos(b: bytes) -> int:
    return _segments(b)[-1][1]


def _dht(b: bytes, k: int = 0) -> int:
    return [i for m, i, _ in _segments(b) if m == 0xC4][k]


B = GOOD["baseline"]
P = GOOD["progressive"]
BAD = {
    "truncated, no end marker": (B[: len(B) // 2], "truncated"),
    "header garbage over the scan header": (B[:_sos(B) - 20] + b"\x55" * (len(B) - _sos(B) + 16) + b"\xff\xd9",
                                           "end-of-image marker before any image data"),
    "not a JPEG": (b"\x00garbage, not a jpeg", "start-of-image"),
    "12-bit samples": (_patched(B, _sof(B) + 4, 12), "12-bit"),
    "zero width": (_patched(_patched(B, _sof(B) + 7, 0), _sof(B) + 8, 0), "0x48 pixels"),
    "two components": (_patched(B, _sof(B) + 9, 2), "2 components"),
    "sampling factor 5": (_patched(B, _sof(B) + 11, 0x51), "sampling factors"),
    "undefined quantisation table": (_patched(B, _sof(B) + 12, 3), "quantisation table 3"),
    "scan names an undeclared component": (_patched(B, _sos(B) + 5, 9), "component 9"),
    "scan uses Huffman table 3": (_patched(B, _sos(B) + 6, 0x33), "Huffman table 3"),
    # DC table counts 0,1,5,... -> 1,0,5,...: as many symbols, more codes than the lengths allow
    "over-full Huffman table": (_patched(_patched(B, _dht(B) + 5, 1), _dht(B) + 6, 0), "more codes"),
    "progressive without its DC tables": (_without(P, 0xC4), "not defined"),
    "lossless process": (_patched(B, _sof(B) + 1, 0xC3), "lossless"),
    "unknown marker": (_patched(B, _segments(B)[0][1] + 1, 0x05), "unknown marker"),
    "second start of image": (B[:2] + B, "second start-of-image"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_what_the_decoder_refuses_is_refused_with_the_reason(name):
    b, reason = BAD[name]
    assert not _decodes_fully(b) or name in ("truncated, no end marker", "unknown marker")
    why = structure_problem(b)
    assert why is not None and reason in why, why


def test_mutated_frames_that_pass_the_check_all_decode():
    """Header bytes overwritten, bits flipped, cut and re-ended, bytes inserted and deleted, stray markers: every
    mutant the check passes decodes (as `verify` and the loaders decode it); the check may refuse more."""
    rng = np.random.default_rng(0)
    bases = [GOOD["baseline"], GOOD["progressive"], GOOD["restart intervals"], jpeg(7, 40, 30)]
    passed = refused = 0
    for t in range(1200):
        b = bytearray(bases[t % len(bases)])
        kind, head = t % 6, min(len(b), 700)
        if kind == 0:
            for _ in range(rng.integers(1, 4)):
                b[rng.integers(2, head)] = rng.integers(0, 256)
        elif kind == 1:
            for _ in range(rng.integers(1, 20)):
                b[rng.integers(2, len(b))] ^= 1 << int(rng.integers(0, 8))
        elif kind == 2:
            b = b[: rng.integers(2, len(b))] + b"\xff\xd9"
        elif kind == 3:
            p = rng.integers(2, len(b))
            b[p:p] = rng.integers(0, 256, rng.integers(1, 8), dtype=np.uint8).tobytes()
        elif kind == 4:
            p = rng.integers(2, len(b))
            del b[p:p + rng.integers(1, 30)]
        else:
            p = rng.integers(2, head - 1)
            b[p], b[p + 1] = 0xFF, rng.integers(0xC0, 0x100)
        x = bytes(b)
        if structure_problem(x) is None:
            passed += 1
            assert _decodes_fully(x), (t, kind)
        else:
            refused += 1
    assert passed > 300 and refused > 300  # both sides exercised


def test_the_check_is_bounded_on_hostile_bytes():
    """Long runs of fill bytes, stuffed zeros and restart markers: linear work, an answer, no exception."""
    for body in (b"\xff" * 200_000, b"\xff\x00" * 100_000, b"\xff\xd0" * 100_000, bytes(200_000)):
        assert structure_problem(b"\xff\xd8" + body) is not None
        assert structure_problem(B[:-2] + body + b"\xff\xd9") is None  # fill, stuffing, restarts: entropy data


def _corrupt_frame(path, index: int) -> None:
    """Overwrite a frame's headers from its middle on (markers at the ends kept): libjpeg refuses it."""
    with h5py.File(path, "a") as f:
        rows = f["images/rgb_left"][()]
        b = bytearray(rows[index].rstrip(b"\0"))
        b[len(b) // 2: -4] = b"\x55" * (len(b) // 2 - 4)
        rows[index] = bytes(b)
        del f["images/rgb_left"]
        f.create_dataset("images/rgb_left", data=rows)


def test_a_frame_the_check_lets_through_is_named_by_the_cache_build_and_the_loader(tmp_path, monkeypatch):
    """The stages that decode every frame they use are the second line: should a frame that libjpeg refuses get
    past ingest (here the check is switched off), the feature cache build and the training loader name its
    shard, trajectory and frame, and the CLI exits 2 with that message, no traceback."""
    from metricnet_data.cli.main import app
    from metricnet_data.sources import jpeg as policy_module
    from metricnet_data.sources.ingest import ingest
    from metricnet_data.store.layout import DatasetError
    from metricnet_data.training.datasets import MetricNetDataset

    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=24)
    _corrupt_frame(src / "a.hdf5", 5)
    monkeypatch.setattr(policy_module, "structure_problem", lambda b: None)
    out = tmp_path / "ds"
    assert ingest("recon", src, out).exit_code == 0
    monkeypatch.undo()

    r = CliRunner().invoke(app, ["features", str(out)])
    assert r.exit_code == 2, r.output
    assert "frame 5" in r.output and "trajectory a" in r.output and "Traceback" not in r.output

    ds = MetricNetDataset([str(out)], "all", image_size=32)
    with pytest.raises(DatasetError, match=r"shard part-\d+\.h5, trajectory a, frame 5"):
        for k in range(len(ds)):
            ds[k]


def test_ingest_names_file_and_frame_with_the_reason(tmp_path):
    from metricnet_data.sources.ingest import ingest

    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=24)
    _corrupt_frame(src / "a.hdf5", 5)
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 2 or r.exit_code == 3
    why = " ".join(str(v) for v in r.build.rejected.values()) if isinstance(r.build.rejected, dict) else str(r.build.rejected)
    assert "frame 5 of images/rgb_left does not decode as an image" in why and "before any image data" in why
