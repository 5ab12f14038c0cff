"""The untrusted-input layer (``metricnet_data.core.untrusted``) and the settings schema (``core.settings``)."""

from __future__ import annotations

import bz2
import os
import struct
import zlib

import h5py
import numpy as np
import pytest
import torch
import yaml

from metricnet_data.core import untrusted as u
from metricnet_data.core.settings import check_section


def test_yaml_without_aliases_tags_or_base60():
    assert u.yaml_loads("a: 4:3\nb: [1, 2]\n") == {"a": "4:3", "b": [1, 2]}
    for text in ("a: &x [1]\nb: *x\n", "a: !!python/object/apply:os.system [true]\n", "a: !!binary aGk=\n",
                 "[" * 200 + "]" * 200):
        with pytest.raises(yaml.YAMLError):
            u.yaml_loads(text)


def test_yaml_file_refuses_fifos_links_and_size(tmp_path):
    os.mkfifo(tmp_path / "fifo.yaml")
    with pytest.raises(ValueError, match="not a regular file"):
        u.yaml_file(tmp_path / "fifo.yaml")
    (tmp_path / "big.yaml").write_text("a: " + "x" * (u.MAX_CONFIG_BYTES + 1))
    with pytest.raises(ValueError, match="too large"):
        u.yaml_file(tmp_path / "big.yaml")
    (tmp_path / "list.yaml").write_text("[1, 2]")
    with pytest.raises(ValueError, match="mapping"):
        u.yaml_file(tmp_path / "list.yaml")


def test_safe_child_refuses_links_and_escapes(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (root / "link").symlink_to(tmp_path / "outside")
    assert u.safe_child("sub/x", root) == root.resolve() / "sub" / "x"
    assert u.safe_child("new/deeper/x", root) == root.resolve() / "new" / "deeper" / "x"
    for bad in ("link/x", "../outside/x", str(tmp_path / "outside" / "x"), "sub/../../outside"):
        with pytest.raises(u.UntrustedInputError):
            u.safe_child(bad, root)


def test_open_regular_refuses_fifo_and_links_under_a_root(tmp_path):
    os.mkfifo(tmp_path / "f")
    with pytest.raises(u.UntrustedInputError, match="not a regular file"):
        u.open_regular(tmp_path / "f")
    (tmp_path / "real").write_bytes(b"x")
    (tmp_path / "ln").symlink_to(tmp_path / "real")
    with pytest.raises(u.UntrustedInputError, match="link"):
        u.open_regular("ln", tmp_path)
    with u.open_regular("real", tmp_path) as f:
        assert f.read() == b"x"


@pytest.mark.parametrize("codec, pack", [("bz2", bz2.compress), ("zlib", zlib.compress)])
def test_decompression_is_capped(codec, pack):
    small = pack(b"abc" * 100)
    assert u.decompress(small, codec, "w") == b"abc" * 100
    bomb = pack(bytes(64 << 20))  # 64 MB of zeros in a few KB
    with pytest.raises(u.UntrustedInputError, match="decompression bomb"):
        u.decompress(bomb, codec, "w")


def test_hdf5_reads_are_capped_for_every_file(tmp_path):
    with h5py.File(tmp_path / "a.h5", "w") as f:
        f.create_dataset("small", data=np.arange(10.0))
        f.create_dataset("unwritten", shape=(10**8,), dtype="f8", chunks=(4096,))
        f.create_dataset("zeros", data=np.zeros(8 << 20), compression="gzip", compression_opts=9, chunks=(1 << 20,))
    with u.h5_open(tmp_path / "a.h5") as f:
        assert u.h5_read(f["small"], "a").tolist() == list(range(10))
        assert len(u.h5_read(f["unwritten"], "a", slice(0, 100))) == 100  # a small part of a large array is fine
        for name in ("unwritten", "zeros"):
            with pytest.raises(u.UntrustedInputError, match="inflate"):
                u.h5_read(f[name], "a")


def test_torch_zip_and_legacy_bombs_are_refused_before_loading(tmp_path):
    torch.save({"w": torch.arange(7.0)}, tmp_path / "ok.pth")
    assert torch.equal(u.torch_load(tmp_path / "ok.pth")["w"], torch.arange(7.0))
    b = bytearray((tmp_path / "ok.pth").read_bytes())
    cd = b.rfind(b"PK\x01\x02")
    b[cd + 24: cd + 28] = struct.pack("<I", 2_000_000_000)
    (tmp_path / "zip.pth").write_bytes(bytes(b))
    with pytest.raises(u.UntrustedInputError, match="zip bomb"):
        u.torch_load(tmp_path / "zip.pth")
    torch.save({"w": torch.arange(7.0)}, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    assert torch.equal(u.torch_load(tmp_path / "legacy.pth")["w"], torch.arange(7.0))
    crafted = (tmp_path / "legacy.pth").read_bytes().replace(b"K\x07N", b"J\x00\x00\x00\x40N", 1)
    (tmp_path / "legacy-bomb.pth").write_bytes(crafted)
    with pytest.raises(u.UntrustedInputError, match="memory bomb"):
        u.torch_load(tmp_path / "legacy-bomb.pth")


def test_safetensors_header_checked_against_the_file(tmp_path):
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(3)}, str(tmp_path / "ok.safetensors"))
    assert u.safetensors_shapes(tmp_path / "ok.safetensors") == {"w": (3,)}
    raw = (tmp_path / "ok.safetensors").read_bytes()
    for name, data in (("len", struct.pack("<Q", 1 << 60) + raw[8:]), ("json", raw[:8] + b"[" + raw[9:]),
                       ("shape", raw.replace(b"[3]", b"[9]"))):
        (tmp_path / f"{name}.safetensors").write_bytes(data)
        with pytest.raises(u.UntrustedInputError, match="not a valid safetensors"):
            u.safetensors_load(tmp_path / f"{name}.safetensors")


def test_names_and_printed_text():
    assert u.check_name("ok-name_1.0") == "ok-name_1.0"
    for bad in ("../x", "a/b", "", "[/]", "a\x1bb", "x" * 200, 5):
        with pytest.raises(ValueError, match="not allowed"):
            u.check_name(bad)
    s = u.shown("a[/]b\x1b[31m" + "y" * 500)
    assert "\x1b" not in s and "\\[/]" in s and s.endswith("more characters)")
    assert "\x1b" not in u.plain("\x1b]0;title\x07") and len(u.plain("z" * 10_000, 100)) < 140


def test_settings_schema_types_bounds_and_unknown_keys():
    defaults = {"width": 8, "lr": 0.1, "on": True, "dims": [1, 2], "sub": {"k": 1}}
    assert check_section({"width": 16, "lr": 1, "dims": [4]}, defaults, "model") == {"width": 16, "lr": 1.0,
                                                                                     "dims": [4]}
    for bad, msg in (({"width": 8.5}, "whole number"), ({"lr": float("inf")}, "finite"), ({"on": 1}, "true or"),
                     ({"dims": 5}, "list"), ({"sub": 5}, "mapping"), ({"widht": 1}, "did you mean"),
                     ({"sub": {"q": 1}}, "unknown")):
        with pytest.raises(ValueError, match=msg):
            check_section(bad, defaults, "model", file="r.yaml")
    with pytest.raises(ValueError, match="r.yaml: model.d_model must be a whole number, at least 1"):
        check_section({"d_model": 10**9}, {"d_model": 384}, "model", file="r.yaml")


def test_decompression_inside_rosbags_readers_is_bounded(tmp_path):
    """ROS2 message-mode zstd frames and ROS1 chunks are inflated inside rosbags' readers: the bag reader bounds
    them like every other decompression (a 64 MiB message from a few kB is refused, a normal one reads back)."""
    import bz2

    import rosbags.rosbag1.reader as r1
    import rosbags.rosbag2.reader as r2
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    from metricnet_data.core.trajectory import SourceError
    from metricnet_data.core.untrusted import UntrustedInputError
    from metricnet_data.sources.bag_io import Bag, bound_rosbags_decompression

    bound_rosbags_decompression()
    bomb = bz2.compress(bytes(64 << 20))
    with pytest.raises(UntrustedInputError, match="bomb"):
        r1.decompressors["bz2"](bomb)
    assert r1.decompressors["bz2"](bz2.compress(b"odometry" * 100)) == b"odometry" * 100

    path = tmp_path / "bag"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    w = Writer(path, version=8)
    w.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    with w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        small = ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String")
        w.write(conn, 1, small)
        w.write(conn, 2, bytes(64 << 20))  # one message of 64 MiB: a few kB once compressed
    with Bag(str(path), "bag") as bag:
        got = []
        with pytest.raises(SourceError, match="bomb"):
            for _, _, raw in bag.messages(list(bag.topics["/chatter"].connections)):
                got.append(bytes(raw))
        assert got == [small]  # the normal message before it read back whole
