"""The README's first command, at tiny sizes: every stage runs as the CLI command a user would type."""

import html
import json

import pytest

from metricnet_data.demo import run_demo

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # every stage end to end: `make test-slow`
def test_quick_demo_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "demo"
    assert run_demo(out, workers=1, quick=True) == 0
    stages = json.loads((out / "demo.json").read_text())
    assert stages and all(s["status"].startswith("ok") for s in stages), stages
    from metricnet_data.demo import DOES_NOT_SHOW, SHOWS

    index = (out / "index.html").read_text()  # says what the run shows and does not, as the README does
    assert html.escape(SHOWS) in index and html.escape(DOES_NOT_SHOW) in index
    table = (out / "eval" / "all" / "table.md").read_text()
    for column in ("oracle (oracle scale)", "oracle (MetricNet)", "NoMaD (v_max/f)", "NoMaD (MetricNet)",
                   "FlowNav (v_max/f)", "FlowNav (MetricNet)", "MetricNav (sim depth) (MetricNet)"):
        assert column in table, column
    # the paper's layout, every cell filled (guided columns on simulator depth: no depth weights in the demo)
    head = "| Method | NoMaD | FlowNav | NaviDiffusor (sim depth) | MetricNav (sim depth) |"
    assert head in table
    paper = table[table.index(head):].split("\n\n")[0]
    rows = [r for r in paper.splitlines() if r.startswith("| Vel.") or r.startswith("| Pos.")]
    assert len(rows) == 2 and all(" - " not in r and "| -" not in r for r in rows), paper
    for rep in ("dataset-scalenet", "dataset-bench", "run-scalenet", "run-nomad", "run-flownav"):
        figs = list((out / "reports" / rep / "figures").glob("*.png"))
        assert figs, rep
        assert all(f.read_bytes().startswith(PNG) for f in figs)
    assert (out / "reports" / "run-scalenet" / "figures" / "phi_scatter.png").exists()
    # a second run reuses every stage that has an output marker
    assert run_demo(out, workers=1, quick=True) == 0
    again = json.loads((out / "demo.json").read_text())
    assert {s["stage"] for s in again if s["status"] == "reused"} >= {s["stage"] for s in stages[:3]}
    # an interrupted training (its checkpoint written, no DONE marker) continues with --resume instead of
    # refusing the existing run folder
    (out / "runs" / "flownav" / "DONE").unlink()
    assert run_demo(out, workers=1, quick=True) == 0
    third = {s["stage"]: s for s in json.loads((out / "demo.json").read_text())}
    fl = next(s for name, s in third.items() if name.startswith("train FlowNav"))
    assert fl["status"] == "ok" and "--resume" in fl["command"]
    assert (out / "runs" / "flownav" / "DONE").exists()
