"""benchmarks/roofline.py: its op counter counts what the formulas say, and ``--quick`` runs on toy sizes."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "roofline.py"


def _module():
    spec = importlib.util.spec_from_file_location("roofline_bench", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_op_recorder_counts_flops_and_bytes_of_a_linear_layer():
    rb = _module()
    lin = torch.nn.Linear(32, 16, bias=False)
    x = torch.randn(4, 32)
    with torch.no_grad():
        calls = rb.record_ops(lambda: lin(x))
        total = rb.count_flops(lambda: lin(x))
    mm = [c for c in calls if c[0] == "mm"]
    assert len(mm) == 1
    assert mm[0][1] == 2 * 4 * 32 * 16 == total  # the recorder and FlopCounterMode agree with 2 * M * N * K
    assert mm[0][2] == 4 * (4 * 32 + 32 * 16 + 4 * 16)  # input, weight (a view: t() moves no bytes), output
    assert not [c for c in calls if c[0] == "t"]


def test_explain_names_small_ops_and_memory_bound():
    rb = _module()
    peak = rb.Peak(threads=1, gemm=100.0, conv=50.0, gemm_bf16=None, bandwidth=10.0)  # balance 10 FLOP/B
    calls = [("mm", 1000, 4000)] * 10 + [("add", 0, 8000)] * 10  # intensity 10000 / 120000 B
    top = [("aten::mm", 0.001, 10), ("aten::add", 0.004, 10)]
    lines = rb.explain(None, peak, calls, top, op_s=0.005, wall=0.02, reps=1)
    why = lines[-1]
    assert "the ops are small" in why and "memory-bound" in why and "outside the ops" in why
    assert "80% of op time goes to ops without FLOPs" in why
    assert "intensity 0.08 FLOP/B" in lines[1]


# one stage of each code path (cache build, MetricNet and policy training, plain and guided sampling); FlowNav and
# the stride-16 cache run the same code with another recipe / layer
STAGES = ("cache-trunk", "metricnet", "nomad", "loop-nomad", "loop-metricnav")


@pytest.mark.slow  # measures the peak and every stage: `make test-slow`
def test_quick_run_covers_every_kind_of_stage(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--trajectories", "2", "--frames", "24", "--batch", "4",
         "--train-steps", "1", "--loop-steps", "2", "--reps", "1", "--threads", "1", "--variants",
         "--workdir", str(tmp_path), "--stages", ",".join(STAGES)],
        capture_output=True, text=True, env=env, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = r.stdout
    assert re.search(r"^\s+1\s+[\d.]+\s+[\d.]+", out, re.M), out  # the 1-thread peak row
    rows = {}
    for name in STAGES:
        m = re.search(rf"^{name}\s+\w+\s+\d+\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)%", out, re.M)
        assert m, f"no row for {name}:\n{out}"
        rows[name] = [float(g) for g in m.groups()]
        assert rows[name][0] > 0 and rows[name][1] > 0, (name, out)
        section = out.split(f"== {name}:")[1].split("\n== ")[0]
        assert "why under 30%" in section or "meets the 30% goal" in section, section
    # Lite0's trunk at 128x96: about 0.18 GFLOP a frame (2 x multiply-adds)
    assert 150 < rows["cache-trunk"][0] < 230, out
    # MetricNav draws 2 x 40 samples through the same U-Net that plain NoMaD runs on 1
    assert rows["loop-metricnav"][0] > 10 * rows["loop-nomad"][0]
    assert re.search(r"full step samples/s: (fp32|bf16 autocast) \(as trained\)", out), out
