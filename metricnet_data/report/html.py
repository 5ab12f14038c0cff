"""A tiny HTML page builder: sections of text, tables and PNG figures (written beside the page and embedded)."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# the reports' page style (dataset, run and evaluation reports)
CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{border-bottom:2px solid #444}h2{margin-top:2em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
figure{margin:1em 0}figcaption{color:#555;font-size:.9em;max-width:900px}img{max-width:100%;border:1px solid #eee}
.note{color:#555}
"""


@dataclass
class Page:
    title: str
    out_dir: Path
    parts: list[str] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)

    def __post_init__(self):
        self.out_dir = Path(self.out_dir)
        (self.out_dir / "figures").mkdir(parents=True, exist_ok=True)

    def h2(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def p(self, text: str, cls: str = "") -> None:
        c = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{c}>{html.escape(text)}</p>")

    def table(self, header: list[str], rows: list[list]) -> None:
        th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>" for r in rows)
        self.parts.append(f"<table><tr>{th}</tr>{body}</table>")

    def figure(self, fig, name: str, caption: str) -> Path:
        path = self.out_dir / "figures" / f"{name}.png"
        fig.savefig(path, dpi=90, bbox_inches="tight", metadata={"Software": None})
        plt.close(fig)
        self.add_png(path, caption)
        return path

    def add_png(self, path: Path, caption: str) -> None:
        data = base64.b64encode(Path(path).read_bytes()).decode()
        self.figures.append(Path(path))
        self.parts.append(
            f'<figure><img alt="{html.escape(Path(path).name)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)} <a href=\"figures/{html.escape(Path(path).name)}\">(png)</a></figcaption></figure>"
        )

    def write(self, name: str = "index.html") -> Path:
        doc = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
               f"<style>{CSS}</style></head><body><h1>{html.escape(self.title)}</h1>{''.join(self.parts)}</body></html>")
        path = self.out_dir / name
        path.write_text(doc)
        return path


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)
