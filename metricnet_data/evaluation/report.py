"""Evaluation reports: raw results (CSV + JSON), the paper's table (markdown + HTML), box plots, trajectory plots.

A report folder holds::

    results.csv          one row per (condition, episode, seed)
    results.json         the same rows plus the run's settings
    timing.json          wall-clock figures (seconds per run, closed-loop steps/s per worker): apart, so that the
                         files above are the same bytes for the same inputs and seeds
    table.md / table.html  the paper's table (rows Vel. / Pos. control, columns NoMaD, FlowNav, NaviDiffusor,
                         MetricNav, all with the MetricNet scale; "-" where a run is missing), then every condition
                         (columns policy [+ guidance] (scale)), counts, and the budget used
    boxplots.png         navigation and exploration side by side (the paper's figure); also per mode:
    boxplot_navigation.png, boxplot_exploration.png   one box per condition, grouped by controller
    trajectories/*.png   top-down paths over the occupancy grid for a few episodes
    index.html           everything above on one page

``combine_reports([REPORT, ...], OUT)`` merges several report folders (e.g. one run per policy, or slices run on
different machines) into one table: rows are concatenated, duplicates of the same (condition, episode, seed)
keep the first.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.robot import METRICNAV_VELOCITY_TARGET_INDEX, TARGET_INDEX
from ..store.layout import atomic_write_bytes, atomic_write_json
from .conditions import ORACLES, paper_target_index

KEY = ["policy", "guidance", "scale", "control", "target_index", "depth", "plan", "mode", "episode", "seed"]
PROTOCOL = 2  # rows of the paper's benchmark protocol (docs/benchmark.md); rows of protocol 1 are read compatibly
PAPER_COLUMNS = ("NoMaD", "FlowNav", "NaviDiffusor", "MetricNav")
PAPER_ROWS = (("velocity", "Vel. control"), ("position", "Pos. control"))
KIND_NAMES = {"nomad": "NoMaD", "flownav": "FlowNav", "oracle": "oracle"}


def _kind_of(policy: str) -> str:
    name = Path(str(policy)).name.lower()
    if str(policy) in ORACLES:
        return "oracle"
    return "flownav" if "flownav" in name else ("nomad" if "nomad" in name else "")


def normalise_rows(df: pd.DataFrame) -> pd.DataFrame:
    """Fill the columns older reports lack, so old and new rows merge into one table.

    Before protocol 2, ``guidance == "navidiffusor"`` was MetricNav without its goal terms (renamed
    ``metricnav-no-goal``), the only depth was the simulator's, and T_W was 3 everywhere."""
    if df.empty:
        return df
    df = df.copy()
    old = df["protocol"].isna() if "protocol" in df else pd.Series(True, index=df.index)
    df["protocol"] = df.get("protocol", pd.Series(np.nan, index=df.index)).fillna(1).astype(int)
    df.loc[old & (df["guidance"] == "navidiffusor"), "guidance"] = "metricnav-no-goal"
    if "depth" not in df:
        df["depth"] = np.nan
    df["depth"] = df["depth"].where(df["depth"].notna(), np.where(df["guidance"] == "none", "none", "sim"))
    if "target_index" not in df:
        df["target_index"] = TARGET_INDEX
    df["target_index"] = df["target_index"].fillna(TARGET_INDEX).astype(int)
    if "policy_kind" not in df:
        df["policy_kind"] = ""
    kinds = df["policy_kind"].fillna("").astype(str)
    df["policy_kind"] = np.where(kinds.isin(["", "policy"]), df["policy"].map(_kind_of), kinds)
    df.loc[df["policy_kind"] == "", "policy_kind"] = "policy"
    if "budget" not in df:
        df["budget"] = "steps:500"
    if "plan" not in df:  # before --select: plain policies executed their first sample
        df["plan"] = np.nan
    df["plan"] = df["plan"].where(df["plan"].notna(), df["guidance"].map(_default_plan))
    return df


def _policy_name(row) -> str:
    kind = str(row.get("policy_kind", "") or _kind_of(row["policy"]))
    if row["policy"] in ORACLES:
        return str(row["policy"])
    return KIND_NAMES.get(kind, Path(str(row["policy"])).name)


def scale_label(scale: str) -> str:
    s = str(scale)
    if s.startswith("scalenet"):
        return "MetricNet"
    if s.startswith("constant-renorm"):
        return "v_max/f, renormalised" if s == "constant-renorm" else f"{s.split(':', 1)[1]} m, renormalised"
    if s.startswith("constant"):
        return "v_max/f" if s == "constant" else f"constant {s.split(':', 1)[1]} m"
    return "oracle scale" if s == "oracle" else s


def method_label(row) -> str:
    """The method's name: NoMaD, FlowNav, NaviDiffusor (NoMaD + its guidance), MetricNav (NoMaD + ours), ...

    Guided methods on the simulator's depth say "sim depth"; a T_W other than the paper's for that cell says so."""
    pol = _policy_name(row)
    g = row["guidance"]
    if g == "none":
        name = pol
    elif g == "navidiffusor":
        name = "NaviDiffusor" if pol == "NoMaD" else f"{pol} + NaviDiffusor guidance"
    elif g == "metricnav":
        name = "MetricNav" if pol == "NoMaD" else f"{pol} + MetricNav"
    elif g == "metricnav-no-goal":
        name = f"{pol} + MetricNav w/o goal"
    else:
        name = f"{pol} + {g}"
    if g != "none" and str(row.get("depth", "")) == "sim":
        name += " (sim depth)"
    tw = int(row.get("target_index", TARGET_INDEX))
    if tw != paper_target_index(g, row["control"]):
        name += f" T_W={tw}"
    return name + plan_suffix(row.get("plan"), g)


def plan_suffix(plan, guidance: str = "none") -> str:
    """`` (medoid of 8)`` for a plain policy's non-default plan (``--select``), else empty."""
    plan = "" if plan is None or (isinstance(plan, float) and not np.isfinite(plan)) else str(plan)
    if guidance != "none" or plan in ("", "first/1", "guided", "nan"):
        return ""
    how, _, k = plan.partition("/")
    return f" ({how} of {k})" if k else f" ({how})"


def _default_plan(guidance) -> str:
    """The plan of a row from before ``--select``: a plain policy executed its first sample, a guided one its own."""
    return "first/1" if guidance == "none" else "guided"


def _row_plan(row: dict) -> str:
    """A raw result row's plan, older rows (no ``plan``) included: what ``normalise_rows`` fills in."""
    p = row.get("plan")
    if p is None or (isinstance(p, float) and not np.isfinite(p)):
        return _default_plan(row.get("guidance", "none"))
    return str(p)


def column_label(row, runs: dict | None = None) -> str:
    """``method (scale)``; ``runs`` names MetricNet runs apart when a report holds several ({spec: name})."""
    scale = str(row["scale"])
    label = scale_label(scale)
    if runs and scale in runs:
        label = f"{label} {runs[scale]}"
    return f"{method_label(row)} ({label})"


def _columns(d: pd.DataFrame) -> pd.Series:
    """Column labels of rows; two MetricNet runs in one report get their run folder's name (else its path), so
    their rows are never averaged together."""
    specs = sorted({str(s) for s in d["scale"] if str(s).startswith("scalenet:")})
    runs = None
    if len(specs) > 1:
        names = {s: Path(s.split(":", 1)[1]).name for s in specs}
        if len(set(names.values())) < len(names):
            names = {s: s.split(":", 1)[1] for s in specs}
        runs = names
    return d.apply(lambda r: column_label(r, runs), axis=1)


def paper_cell(row) -> str | None:
    """Which column of the paper's table a row fills (MetricNet scale, the paper's T_W), or None."""
    if not str(row["scale"]).startswith("scalenet"):
        return None
    if int(row.get("target_index", TARGET_INDEX)) != paper_target_index(row["guidance"], row["control"]):
        return None
    return PAPER_CELLS.get((str(row.get("policy_kind", "")), row["guidance"]))


PAPER_CELLS = {("nomad", "none"): "NoMaD", ("flownav", "none"): "FlowNav", ("nomad", "navidiffusor"): "NaviDiffusor",
               ("nomad", "metricnav"): "MetricNav"}
"""The paper table's column of each (policy kind, guidance): the guided columns steer NoMaD."""


def paper_table(df: pd.DataFrame, mode: str) -> pd.DataFrame:
    """The paper's layout: rows Vel. / Pos. control, columns NoMaD, FlowNav, NaviDiffusor, MetricNav (NaN where no
    run filled the cell). A guided column uses Depth-Anything-V2 rows when there are any, else simulator-depth rows,
    and is then named "... (sim depth)"."""
    d = df[df["mode"] == mode].copy()
    cells = {r: {} for _, r in PAPER_ROWS}
    names = {c: c for c in PAPER_COLUMNS}
    if not d.empty:
        d["cell"] = d.apply(paper_cell, axis=1)
        d = d[d["cell"].notna()]
        for col in PAPER_COLUMNS:
            part = d[d["cell"] == col]
            if col in ("NaviDiffusor", "MetricNav") and not part.empty:
                model = part[part["depth"] == "model"]
                if model.empty:
                    names[col] = f"{col} (sim depth)"
                part = model if not model.empty else part
            plans = sorted(set(part["plan"].astype(str))) if "plan" in part else []
            if len(plans) > 1:  # a report holding several plans: the paper's (the first sample; MetricNav's K = 40)
                pick = next((p for p in ("first/1", "guided/40", "guided") if p in plans), None)
                pick = pick or next((p for p in plans if p.startswith("first/")), None)
                pick = pick or max(plans, key=_plan_samples)
                part = part[part["plan"].astype(str) == pick]
                plans = [pick]
            if plans and col in ("NoMaD", "FlowNav"):
                names[col] += plan_suffix(plans[0])
            for ctl, rname in PAPER_ROWS:
                v = part[part["control"] == ctl][score_column(mode)]
                cells[rname][col] = float(v.mean()) if len(v) else np.nan
    t = pd.DataFrame.from_dict(cells, orient="index")[list(PAPER_COLUMNS)]
    t.columns = [names[c] for c in PAPER_COLUMNS]
    return t


def budgets_used(df: pd.DataFrame) -> list[str]:
    return sorted(set(df["budget"].astype(str))) if not df.empty and "budget" in df else []


PAPER_NOTE = (
    "NoMaD and FlowNav: the policies alone. NaviDiffusor: NoMaD sampled once with NaviDiffusor's collision guidance "
    "(timesteps k <= 6, fixed scale 0.4 inside its cost). MetricNav: NoMaD + MetricNet + goal and collision guidance "
    "({k}; waypoint {w} for the goal direction). Every cell executes MetricNet-scaled waypoints; '(sim depth)': the "
    "guidance saw the simulator's true depth instead of Depth-Anything-V2 (an ablation); '-': not run. "
    "Navigation counts progress from the spawn (a robot that never moves scores 0)."
)


def _plan_samples(plan: str) -> int:
    """K of a ``plan`` value (``medoid/8``, ``guided/40``); 0 when it names none (rows older than K was recorded)."""
    tail = str(plan).rpartition("/")[2]
    return int(tail) if tail.isdigit() else 0


def _metricnav_settings(settings: dict, key: str) -> set:
    """The MetricNav ``key`` values (``num_samples``, ``goal_waypoint``) in a report's settings (a combined report's:
    in each part's)."""
    parts = [settings] + list((settings.get("settings") or {}).values()) if isinstance(settings, dict) else []
    out = set()
    for st in parts:
        loop = (st.get("loop") or {}) if isinstance(st, dict) else {}
        v = (loop.get("metricnav") or {}).get(key) if isinstance(loop, dict) else None
        if isinstance(v, int) and not isinstance(v, bool):
            out.add(v)
    return out


def paper_note(df: pd.DataFrame, settings: dict | None = None) -> str:
    """PAPER_NOTE with the MetricNav samples K and goal waypoint the report's rows and settings used."""
    rows = df[df["guidance"].isin(["metricnav", "metricnav-no-goal"])] if not df.empty else df
    ks = sorted({_plan_samples(p) for p in rows.get("plan", pd.Series(dtype=str)).astype(str)} - {0})
    if not ks and len(rows):  # rows written before the plan recorded K: the settings say
        ks = sorted(_metricnav_settings(settings or {}, "num_samples"))
    if len(ks) > 1 and not (rows.get("plan", pd.Series(dtype=str)).astype(str) != "guided").any():
        k = "K samples as `eval sim --samples` set them, the paper's 40"  # old rows, parts that differ: unknown
    else:
        k = "K = 40" if ks in ([], [40]) else "K = " + ", ".join(map(str, ks)) + " samples, the paper's 40"
    ws = sorted(_metricnav_settings(settings or {}, "goal_waypoint")) or [5]
    return PAPER_NOTE.format(k=k, w=", ".join(map(str, ws)))


def budget_text(key: str) -> str:
    """``time:2x[,cap:N]`` / ``steps:N`` (the ``budget`` column) in words."""
    parts = dict(p.split(":", 1) for p in str(key).split(",") if ":" in p)
    if "time" in parts:
        cap = f", capped at {parts['cap']} steps" if "cap" in parts else ""
        return (f"simulated time, {parts['time'].rstrip('x')} x path length / v_max (position-control steps take "
                f"their rotate-translate time, velocity steps one control period: both controllers could finish "
                f"every episode){cap}")
    if "steps" in parts:
        return f"{parts['steps']} steps per episode (velocity control covers at most v_max / f per step)"
    return str(key)


def score_column(mode: str) -> str:
    return "fraction" if mode == "navigation" else "distance"


def summary_table(df: pd.DataFrame, mode: str) -> pd.DataFrame:
    """Mean score: rows Velocity/Position control, columns policy (+ guidance) and scale."""
    d = df[df["mode"] == mode].copy()
    if d.empty:
        return pd.DataFrame()
    d["column"] = _columns(d)
    d["row"] = d["control"].map({"velocity": "Vel. control", "position": "Pos. control"}).fillna(d["control"])
    t = d.pivot_table(index="row", columns="column", values=score_column(mode), aggfunc="mean")
    order = [r for r in ("Vel. control", "Pos. control") if r in t.index] + [
        r for r in t.index if r not in ("Vel. control", "Pos. control")
    ]
    return t.loc[order]


def _counts(df: pd.DataFrame, mode: str) -> pd.DataFrame:  # noqa: D103
    d = df[df["mode"] == mode].copy()
    d["column"] = _columns(d)
    return d.groupby(["control", "column"]).agg(
        runs=("seed", "size"), success=("success", "mean"), collided=("collided", "mean"), steps=("steps", "mean")
    )


def table_markdown(t: pd.DataFrame, mode: str, title: str | None = None) -> str:
    if t.empty:
        return ""
    what = "Goal reached (fraction of the topomap)" if mode == "navigation" else "Distance before collision (m)"
    cols = list(t.columns)
    lines = [f"**{title or what + ', mean over episodes and seeds'}**", "", "| Method | " + " | ".join(cols) + " |",
             "|---|" + "---|" * len(cols)]
    for r, vals in t.iterrows():
        best = np.nanmax(vals.values) if np.isfinite(vals.values).any() else np.nan
        cells = []
        for v in vals.values:
            s = "-" if not np.isfinite(v) else f"{v:.2f}"
            cells.append(f"**{s}**" if np.isfinite(v) and v == best and len(cols) > 1 else s)
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_html(t: pd.DataFrame, mode: str, title: str | None = None) -> str:
    if t.empty:
        return ""
    what = "Goal reached &uarr;" if mode == "navigation" else "Distance before collision (m) &uarr;"
    if title:
        what = html.escape(title)
    cols = list(t.columns)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    rows = []
    for r, vals in t.iterrows():
        best = np.nanmax(vals.values) if np.isfinite(vals.values).any() else np.nan
        cells = "".join(
            "<td>-</td>" if not np.isfinite(v) else (f"<td><b>{v:.2f}</b></td>" if v == best and len(cols) > 1
                                                       else f"<td>{v:.2f}</td>")
            for v in vals.values
        )
        rows.append(f"<tr><th>{html.escape(str(r))}</th>{cells}</tr>")
    return (
        f"<table border='1' cellpadding='4' style='border-collapse:collapse'><caption>{what}</caption>"
        f"<tr><th>Method</th>{head}</tr>{''.join(rows)}</table>"
    )


def _draw_boxes(ax, df: pd.DataFrame, mode: str) -> bool:
    import matplotlib.pyplot as plt

    d = df[df["mode"] == mode].copy()
    if d.empty:
        return False
    d["column"] = _columns(d)
    cols = sorted(d["column"].unique())
    controls = [c for c in ("velocity", "position") if c in set(d["control"])]
    colours = plt.get_cmap("tab10")
    width = 0.8 / max(len(controls), 1)
    for ci, ctl in enumerate(controls):
        data, pos = [], []
        for j, col in enumerate(cols):
            v = d[(d["control"] == ctl) & (d["column"] == col)][score_column(mode)].to_numpy(dtype=float)
            if len(v):
                data.append(v)
                pos.append(j + (ci - (len(controls) - 1) / 2) * width)
        if not data:
            continue
        bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showmeans=True)
        for b in bp["boxes"]:
            b.set_facecolor(colours(ci))
            b.set_alpha(0.6)
        ax.plot([], [], color=colours(ci), lw=8, alpha=0.6, label=f"{ctl} control")
    ax.set_xticks(range(len(cols)))
    # "NaviDiffusor (sim depth) (MetricNet)" -> method over scale: readable upright where the page scales it down
    ax.set_xticklabels([_two_lines(c) for c in cols], fontsize=8)
    ax.set_ylabel("fraction of topomap reached" if mode == "navigation" else "distance before collision (m)")
    ax.set_title("Navigation" if mode == "navigation" else "Exploration")
    if mode == "navigation":
        ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8, loc="best")
    ax.grid(axis="y", alpha=0.3)
    return True


def _two_lines(label: str) -> str:
    """A condition label's last parenthesis (its scale) on a second line."""
    head, sep, tail = label.rpartition(" (")
    return f"{head}\n({tail}" if sep and head else label


def _n_boxes(df: pd.DataFrame, mode: str) -> int:
    d = df[df["mode"] == mode]
    return max(1, len(_columns(d).unique()) * max(1, d["control"].nunique())) if len(d) else 1


def boxplot(df: pd.DataFrame, mode: str, path: Path) -> bool:
    """One box per condition (score per episode and seed), velocity and position control side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if df.empty or not (df["mode"] == mode).any():
        return False
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * _n_boxes(df, mode)), 3.8))
    _draw_boxes(ax, df, mode)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def boxplots(df: pd.DataFrame, path: Path) -> bool:
    """The paper's figure: navigation and exploration panels side by side, boxes per method and scale, coloured by
    controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in ("navigation", "exploration") if not df.empty and (df["mode"] == m).any()]
    if not modes:
        return False
    widths = [max(4.0, 0.9 * _n_boxes(df, m)) for m in modes]
    fig, axes = plt.subplots(1, len(modes), figsize=(sum(widths), 4.0), squeeze=False,
                             gridspec_kw={"width_ratios": widths})
    for ax, m in zip(axes[0], modes):
        _draw_boxes(ax, df, m)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def trajectory_plot(occupancy, topomap: np.ndarray, paths: dict[str, np.ndarray], title: str, path: Path, *,
                    robot_radius: float) -> None:
    """Top-down view: clearance map (obstacles black, the ``robot_radius`` contour red: the episode's), topomap
    nodes, one line per condition, x at collisions.

    ``occupancy``: None or ``(clearance (H, W) metres or blocked bool, origin (x0, y0), resolution)`` with rows
    along y, columns along x (image layout, origin at cell (0, 0)).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    if occupancy is not None:
        grid, (x0, y0), res = occupancy
        grid = np.asarray(grid)
        clear = (~grid).astype(float) if grid.dtype == bool else np.clip(grid, 0.0, 0.6) / 0.6
        h, w = clear.shape
        ext = (x0, x0 + w * res, y0, y0 + h * res)
        ax.imshow(clear, cmap="gray", origin="lower", vmin=0, vmax=1.0, extent=ext, interpolation="nearest")
        if grid.dtype != bool:
            ax.contour(np.asarray(grid), levels=[float(robot_radius)], colors="tab:red", linewidths=0.4, origin="lower",
                       extent=ext)
    tm = np.asarray(topomap)
    ax.plot(tm[:, 0], tm[:, 1], ".", color="tab:green", ms=3, label="topomap")
    ax.plot(tm[0, 0], tm[0, 1], "o", color="tab:green", ms=7)
    ax.plot(tm[-1, 0], tm[-1, 1], "*", color="tab:green", ms=12)
    cm = plt.get_cmap("tab10")
    for i, (label, p) in enumerate(paths.items()):
        p = np.asarray(p)
        if p is None or len(p) == 0:
            continue
        collided = label.endswith("[collided]")
        ax.plot(p[:, 0], p[:, 1], "-", color=cm(i % 10), lw=1.4, label=label)
        if collided:
            ax.plot(p[-1, 0], p[-1, 1], "x", color=cm(i % 10), ms=9, mew=2)
    pad = 1.5
    ax.set_xlim(min(tm[:, 0].min(), *(np.asarray(p)[:, 0].min() for p in paths.values() if len(p))) - pad,
                max(tm[:, 0].max(), *(np.asarray(p)[:, 0].max() for p in paths.values() if len(p))) + pad)
    ax.set_ylim(min(tm[:, 1].min(), *(np.asarray(p)[:, 1].min() for p in paths.values() if len(p))) - pad,
                max(tm[:, 1].max(), *(np.asarray(p)[:, 1].max() for p in paths.values() if len(p))) + pad)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, rows: list[dict], settings: dict, trajectory_figs: list[str] | None = None,
                 timing: dict | None = None) -> dict:
    """Write results.csv/json, timing.json, tables, box plots and index.html; returns {mode: table as nested dict}.

    Wall-clock figures (a row's ``seconds``) go to ``timing.json`` with ``timing``: the results depend on the inputs
    and seeds only."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    df = normalise_rows(pd.DataFrame(rows))
    if not df.empty:
        df = df.sort_values(KEY, kind="stable").reset_index(drop=True)
    timing = dict(timing or {})
    if "seconds" in df:
        keep = [c for c in KEY if c in df]
        timed = df[pd.to_numeric(df["seconds"], errors="coerce").notna()]
        timing["runs"] = list(timing.get("runs", [])) + timed[keep + ["seconds"]].to_dict(orient="records")
        df = df.drop(columns="seconds")
    atomic_write_bytes(out / "results.csv", df.to_csv(index=False).encode())
    atomic_write_json(out / "results.json", {"settings": settings, "results": df.to_dict(orient="records")})
    atomic_write_json(out / "timing.json", timing)
    tables: dict = {}
    md_parts, html_parts, figs = ["# Closed-loop simulation benchmark\n"], [], []
    budgets = budgets_used(df)
    if budgets:
        line = "Budget: " + "; ".join(budget_text(b) for b in budgets) + "."
        md_parts.append(line + "\n")
        html_parts.append(f"<p>{html.escape(line)}</p>")
    note = paper_note(df, settings)
    for mode in ("navigation", "exploration"):
        if df.empty or not (df["mode"] == mode).any():
            continue
        pt = paper_table(df, mode)
        tables[f"{mode} (paper layout)"] = {r: {c: (None if not np.isfinite(v) else float(v)) for c, v in vals.items()}
                                            for r, vals in pt.to_dict(orient="index").items()}
        what = "Goal reached (fraction of the topomap)" if mode == "navigation" else "Distance before collision (m)"
        title = (f"{what}, the paper's layout: MetricNet scale, T_W = {TARGET_INDEX} (MetricNav under velocity "
                 f"control: T_W = {METRICNAV_VELOCITY_TARGET_INDEX})")
        md_parts.append(f"## {mode.capitalize()}\n\n" + table_markdown(pt, mode, title) + "\n" + note + "\n")
        html_parts.append(f"<h2>{mode.capitalize()}</h2>" + table_html(pt, mode, title)
                          + f"<p><small>{html.escape(note)}</small></p>")
        t = summary_table(df, mode)
        tables[mode] = {r: {c: (None if not np.isfinite(v) else float(v)) for c, v in vals.items()}
                        for r, vals in t.to_dict(orient="index").items()}
        md_parts.append(f"### Every condition ({mode})\n\n" + table_markdown(t, mode))
        cnt = _counts(df, mode)
        md_parts.append("\n| control | condition | runs | success | collided | mean steps |\n|---|---|---|---|---|---|\n" +
                        "".join(f"| {c} | {col} | {int(r.runs)} | {r.success:.2f} | {r.collided:.2f} | {r.steps:.1f} |\n"
                                for (c, col), r in cnt.iterrows()))
        html_parts.append(f"<h3>Every condition ({mode})</h3>" + table_html(t, mode))
        png = out / f"boxplot_{mode}.png"
        if boxplot(df, mode, png):
            figs.append(png.name)
            md_parts.append(f"\n![{mode}]({png.name})\n")
            html_parts.append(f"<p><img src='{png.name}'></p>")
    if boxplots(df, out / "boxplots.png"):
        has = {m for m in ("navigation", "exploration") if (df["mode"] == m).any()}
        if len(has) == 2:  # the paper's figure: both panels side by side
            md_parts.append("\n## Navigation and exploration\n\n![navigation and exploration](boxplots.png)\n")
            html_parts.append("<h2>Navigation and exploration</h2><p><img src='boxplots.png'></p>")
        else:  # one panel only: its box plot is above, so say what is missing instead of showing it twice
            missing = ({"navigation", "exploration"} - has).pop()
            line = (f"This run has no {missing} mode, so the paper's two-panel figure has one panel, shown above "
                    f"(`eval sim --mode navigation --mode exploration` runs both).")
            md_parts.append("\n## Navigation and exploration\n\n" + line + "\n")
            html_parts.append(f"<h2>Navigation and exploration</h2><p class='note'>{html.escape(line)}</p>")
    for f in trajectory_figs or []:
        md_parts.append(f"\n![trajectory]({f})\n")
        html_parts.append(f"<p><img src='{html.escape(f)}'></p>")
    md = "\n".join(md_parts)
    atomic_write_bytes(out / "table.md", md.encode())
    body = "".join(html_parts)
    atomic_write_bytes(out / "table.html", f"<html><body>{body}</body></html>".encode())
    settings_html = html.escape(json.dumps(settings, indent=2, default=str))
    from ..report.html import CSS

    atomic_write_bytes(out / "index.html", (
        "<!doctype html><html><head><meta charset='utf-8'><title>metricnet-data eval sim</title>"
        f"<style>{CSS}pre{{white-space:pre-wrap;text-align:left}}</style></head><body>"
        f"<h1>Closed-loop simulation benchmark</h1>{body}<h2>Settings</h2><pre>{settings_html}</pre>"
        "<p>Raw results: <a href='results.csv'>results.csv</a>, <a href='results.json'>results.json</a></p>"
        "</body></html>").encode())
    return tables


def combine_reports(reports: list[Path], out: Path) -> dict:
    """Merge the raw results of several report folders into one report (tables and box plots, no new runs)."""
    import shutil

    rows: list[dict] = []
    settings: dict = {"combined_from": [str(r) for r in reports], "settings": {}}
    seen = set()
    figs: list[str] = []
    out = Path(out)
    timed: list[dict] = []
    for r in reports:
        p = Path(r) / "results.json"
        if not p.exists():
            raise FileNotFoundError(f"{p}: not an evaluation report (no results.json); pass folders `eval sim --out` wrote")
        timed.extend(_timing_runs(Path(r) / "timing.json"))
        data = read_report_json(p)
        settings["settings"][str(r)] = data.get("settings", {})
        src = Path(r) / "trajectories"
        if src.is_dir() and src.resolve() != (out / "trajectories").resolve():
            for f in sorted(src.glob("*.png")):
                if f.is_symlink() or not f.is_file():  # never copy bytes from outside the report folder
                    continue
                name = f"trajectories/{Path(r).name}-{f.name}"
                (out / "trajectories").mkdir(parents=True, exist_ok=True)
                shutil.copyfile(f, out / name)
                figs.append(name)
        results = data.get("results", [])
        if not isinstance(results, list) or not all(isinstance(row, dict) for row in results):
            raise ValueError(f"{p}: 'results' is not a list of rows; pass folders `eval sim --out` wrote")
        for row in results:
            k = tuple(_row_plan(row) if c == "plan" else row.get(c) for c in KEY)
            if any(isinstance(v, (list, dict)) for v in k):
                raise ValueError(f"{p}: a row whose {', '.join(KEY)} are not plain values")
            if k in seen:
                continue
            seen.add(k)
            rows.append(row)
    return write_report(out, rows, settings, figs, timing={"runs": timed} if timed else None)


MAX_REPORT_JSON_BYTES = 256 << 20


def read_report_json(path: Path) -> dict:
    """A report folder's JSON file as a mapping; ValueError naming the file when it is a link, not a regular file,
    over 256 MB, not JSON, nested too deep to parse, or not a mapping (it is never followed out of its folder)."""
    path = Path(path)
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path}: not a regular file (a link or a device); report files are read only as written")
    if path.stat().st_size > MAX_REPORT_JSON_BYTES:
        raise ValueError(f"{path}: over {MAX_REPORT_JSON_BYTES >> 20} MB, larger than any report eval sim writes")
    try:
        data = json.loads(path.read_bytes())
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{path}: not a JSON report file ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a report file (a JSON {type(data).__name__}, expected a mapping)")
    return data


def _timing_runs(path: Path) -> list[dict]:
    """The per-run wall-clock seconds of a report's timing.json; [] when it is missing or not what eval sim writes
    (timings are informative: a bad file loses them, not the results)."""
    try:
        runs = read_report_json(path).get("runs", []) if path.exists() or path.is_symlink() else []
    except (OSError, ValueError):
        return []
    out = []
    for r in runs if isinstance(runs, list) else []:
        try:
            seconds = float(r["seconds"])
        except (TypeError, KeyError, ValueError, OverflowError):
            continue
        if math.isfinite(seconds):
            out.append({k: r[k] for k in KEY if isinstance(r.get(k), (str, int, float))} | {"seconds": seconds})
    return out
