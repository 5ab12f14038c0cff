"""``evaluation.benchmark.run_eval_sim``: what ``eval sim`` does, called from Python with the same checks, the
same report and the same exit status as the command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.evaluation.benchmark import EvalSimSpec, EvalSpecError, run_eval_sim
from test_eval_closed_loop import make_benchmark


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    return make_benchmark(tmp_path_factory.mktemp("evalspec") / "bench", episodes=2, size=32)


@pytest.mark.parametrize("opts,message", [
    (["--mode", "bogus"], "--mode must be navigation or exploration, got 'bogus'"),
    (["--scale", "bogus"], "--scale must be constant, constant:PHI"),
    (["--guidance", "metricnav"], "Depth-Anything"),
    (["--seeds", "0"], "--seeds, --max-steps and --workers must be at least 1"),
    (["--shard-index", "2", "--num-shards", "2"], "--shard-index must be in [0, 2) (got 2)"),
    (["--executor", "dask"], "--executor must be local or ray, got 'dask'"),
    (["--select", "medoid"], "--select medoid chooses among samples"),
])
def test_a_bad_spec_from_python_gets_the_command_s_error(bench, tmp_path, opts, message):
    r = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(bench), *opts, "--out", str(tmp_path / "cli")])
    assert r.exit_code == 2 and message in " ".join(r.output.split()), r.output
    with pytest.raises(EvalSpecError) as e:
        run_eval_sim(_spec_from(bench, opts), tmp_path / "py")
    assert message in str(e.value)
    assert "error: " + " ".join(str(e.value).split()) in " ".join(r.output.split())
    assert not (tmp_path / "py").exists() and not (tmp_path / "cli").exists()


def _spec_from(bench: Path, opts: list[str]) -> EvalSimSpec:
    """The spec the command builds from ``opts`` (one option and its value, or two)."""
    repeated = {"mode", "scale", "guidance", "policy", "control"}
    kw: dict = {}
    for flag, value in zip(opts[::2], opts[1::2]):
        key = flag[2:].replace("-", "_")
        kw[key] = [value] if key in repeated else int(value) if value.isdigit() else value
    return EvalSimSpec(episodes=bench, **kw)


def test_python_and_command_write_the_same_report(bench, tmp_path):
    args = ["--policy", "oracle", "--scale", "oracle", "--scale", "constant", "--control", "velocity", "--seeds", "2",
            "--max-steps", "6", "--render-size", "24", "--trajectory-plots", "1", "--mode", "navigation", "--mode",
            "exploration"]
    r = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(bench), *args, "--out", str(tmp_path / "cli")])
    assert r.exit_code == 0, r.output
    spec = EvalSimSpec(episodes=str(bench), scale=["oracle", "constant"], control="velocity", seeds=2, max_steps=6,
                       render_size=24, plots=1, mode=["navigation", "exploration"], workers=2)
    assert run_eval_sim(spec, tmp_path / "py") == 0
    for f in ("results.csv", "results.json", "table.md"):
        assert (tmp_path / "py" / f).read_bytes() == (tmp_path / "cli" / f).read_bytes(), f
    assert len(json.loads((tmp_path / "py" / "results.json").read_text())["results"]) == 2 * 2 * 2 * 2
    assert len(list((tmp_path / "py" / "trajectories").glob("*.png"))) == 1
