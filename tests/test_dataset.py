"""store.open_dataset: one object per dataset, whose shard list is the manifest's (never the folder's files)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from dataset_factory import make_dataset
from metricnet_data.store.dataset import open_dataset
from metricnet_data.store.layout import DatasetError


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("handle") / "ds", n_traj=4, frames=24, image_size=(80, 60),
                        test_fraction=0.5)


def test_the_handle_holds_what_the_manifest_lists(root):
    ds = open_dataset(root)
    man = json.loads((root / "manifest.json").read_text())
    assert ds.manifest == man and ds.name == man["name"] and ds.labels == man["labels"]
    assert ds.shard_names == [sh["file"] for sh in man["shards"]]
    assert ds.manifest_sha256 == hashlib.sha256((root / "manifest.json").read_bytes()).hexdigest()
    # the digest checkpoints record (eval scalenet compares it): sha256 of the sorted shard digests, one a line
    shas = sorted(sh["sha256"] for sh in man["shards"])
    assert ds.content_digest == hashlib.sha256("\n".join(shas).encode()).hexdigest()
    groups = {g for per in man["split"]["groups"].values() for g in per["train"]}
    assert ds.split_groups("train") == sorted(groups) and set(ds.split_groups()) >= groups
    poses = ds.all_poses(checked=True)
    assert len(poses) == man["totals"]["trajectories"] == len(ds.trajectories())
    assert len(ds.segments()) == man["totals"]["segments"]
    tp = poses[0]
    reader = ds.reader()
    assert reader.jpeg(tp.shard, tp.traj_id, 0)[:2] == b"\xff\xd8"
    reader.close()


def test_a_shard_the_manifest_does_not_list_is_never_opened(root, tmp_path):
    work = tmp_path / "ds"
    shutil.copytree(root, work)
    shutil.copyfile(work / "shards" / open_dataset(work).shard_names[0], work / "shards" / "part-00099.h5")
    ds = open_dataset(work)
    assert "part-00099.h5" not in ds.shard_names
    with pytest.raises(DatasetError, match="lists no shard 'part-00099.h5'"):
        ds.shard_path("part-00099.h5")
    with pytest.raises(DatasetError, match="lists no shard"):
        ds.poses("../manifest.json")


def test_refusals_name_the_folder_or_the_file(root, tmp_path):
    with pytest.raises(DatasetError, match="no such dataset folder"):
        open_dataset(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    with pytest.raises(DatasetError, match=r"half: no manifest\.json.*finish it here"):
        open_dataset(tmp_path / "half", incomplete="finish it here")
    work = tmp_path / "ds"
    shutil.copytree(root, work)
    man = json.loads((work / "manifest.json").read_text())
    (work / "manifest.json").write_text(json.dumps({**man, "format_version": 9}))
    with pytest.raises(DatasetError, match=r"manifest\.json: format version 9"):
        open_dataset(work)
    assert open_dataset(work, any_version=True).manifest["format_version"] == 9
    man["shards"] = [{"file": "../escape.h5"}, {"file": "part-00000.h5"}]
    (work / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match=r"manifest\.json: shard entry 0 names '\.\./escape\.h5'") as e:
        open_dataset(work)
    # every problem, for `verify`: the escape, and the second entry's missing sha256, bytes and trajectories
    assert len(e.value.problems) == 4 and sum("part-00000.h5 has no valid" in p for p in e.value.problems) == 3
    (work / "manifest.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match=r"manifest\.json.*JSON list"):
        open_dataset(work)


def test_benchmark_episodes_come_from_the_manifest_shards_only(tmp_path):
    """A leftover shard beside the listed ones (another run's, which `verify` flags) is not read by the
    evaluation: neither its episodes nor its damage reach the benchmark."""
    from test_eval_closed_loop import make_benchmark

    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.store.verify import verify_dataset

    bench = make_benchmark(tmp_path / "bench", episodes=2, size=32)
    want = [e.episode_id for e in load_episodes(bench)]
    first = open_dataset(bench).shard_names[0]
    shutil.copyfile(bench / "shards" / first, bench / "shards" / "part-00098.h5")  # the same episodes again
    (bench / "shards" / "part-00099.h5").write_bytes(b"not an HDF5 file")
    rejected: list = []
    assert [e.episode_id for e in load_episodes(bench, rejected=rejected)] == want and not rejected
    assert [e.episode_id for e in load_episodes(bench)] == want
    assert sum("does not list" in p for p in verify_dataset(bench, decode_images=False).problems) == 2
