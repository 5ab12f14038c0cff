import importlib.util

import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app

HAVE_HABITAT = importlib.util.find_spec("habitat_sim") is not None


@pytest.mark.skipif(HAVE_HABITAT, reason="habitat-sim is installed")
def test_habitat_backend_missing_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--backend", "habitat", "--out", str(tmp_path / "h")])
    assert r.exit_code == 2
    assert "habitat-sim is not installed" in r.output and "--backend embree" in r.output
    assert not (tmp_path / "h").exists()


@pytest.mark.habitat
@pytest.mark.skipif(not HAVE_HABITAT, reason="habitat-sim is not installed")
def test_habitat_backend_renders_a_scene(tmp_path):
    from metricnet_data.sim.scenes import export_glb, generate_scene
    from metricnet_data.sim.synth import synthesize
    from metricnet_data.store.verify import verify_dataset

    export_glb(generate_scene(0), tmp_path / "mp3d" / "s0" / "s0.glb")
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=1, per_scene=1,
                     backend="habitat", image_size=(32, 24), purpose="policy")
    assert res.exit_code == 0
    assert verify_dataset(tmp_path / "out").ok
