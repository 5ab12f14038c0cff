import json
import re

from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.store.builder import build_dataset
from store_fixtures import TOY_CFG, toy_read, toy_sources

PNG = b"\x89PNG\r\n\x1a\n"


def _check_pngs(page):
    html = page.read_text()
    links = re.findall(r'href="(figures/[^"]+\.png)"', html)
    assert links, "no figures in the page"
    for rel in links:
        p = page.parent / rel
        data = p.read_bytes()
        assert data.startswith(PNG) and b"IEND" in data[-16:], p
    import matplotlib.image as mpimg

    for rel in links:
        assert mpimg.imread(page.parent / rel).size > 0
    return links


def test_dataset_report(tmp_path):
    build_dataset(tmp_path / "ds", "toy", toy_sources(4), toy_read, TOY_CFG)
    r = CliRunner().invoke(app, ["report", str(tmp_path / "ds"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    links = _check_pngs(tmp_path / "rep" / "index.html")
    assert {"figures/phi_hist.png", "figures/samples.png", "figures/topdown.png"} <= set(links)


def test_run_report_from_metrics(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"epoch": e, "train_loss": 1.0 / (e + 1), "test_loss": 1.2 / (e + 1), "test_mae_m": 0.1 / (e + 1)} for e in range(4)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "predictions.csv").write_text("phi_true,phi_pred\n0.1,0.12\n0.2,0.18\n0.3,0.33\n")
    r = CliRunner().invoke(app, ["report", str(run), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    links = _check_pngs(tmp_path / "rep" / "index.html")
    assert "figures/phi_scatter.png" in links and "figures/losses.png" in links


def test_run_report_of_one_evaluation_says_so(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    row = {"epoch": 1, "train_loss": 0.2, "mae_m": 0.07, "rel_err": 0.3, "turning_samples": 2025}
    (run / "metrics.jsonl").write_text(json.dumps(row) + "\n")
    r = CliRunner().invoke(app, ["report", str(run), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "One evaluation so far" in html and "0.07" in html and "mae_m" in html
    assert "figures/losses.png" in _check_pngs(tmp_path / "rep" / "index.html")


def test_report_unknown_folder(tmp_path):
    r = CliRunner().invoke(app, ["report", str(tmp_path), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 2 and "neither a dataset" in r.output


def test_rows_from_before_plans_get_the_plan_a_raw_row_would_be_keyed_by():
    """normalise_rows (tables) and _row_plan (eval combine's dedupe) must agree on what an old row executed."""
    import numpy as np
    import pandas as pd

    from metricnet_data.evaluation.report import _row_plan, normalise_rows

    raw = [{"policy": "runs/nomad", "guidance": "none", "scale": "constant", "control": "velocity", "episode": "e",
            "seed": 0},
           {"policy": "runs/nomad", "guidance": "metricnav", "scale": "scalenet:x", "control": "position",
            "episode": "e", "seed": 0},
           {"policy": "runs/nomad", "guidance": "none", "scale": "constant", "control": "position", "episode": "e",
            "seed": 0, "plan": "mean/8"}]
    df = normalise_rows(pd.DataFrame(raw))
    assert list(df["plan"]) == ["first/1", "guided", "mean/8"]
    assert [_row_plan(r) for r in raw] == list(df["plan"])
    raw[0]["plan"] = np.nan  # a csv round trip turns a missing plan into NaN
    assert _row_plan(raw[0]) == "first/1"
