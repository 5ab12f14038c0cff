"""The package's import structure (docs/CONTRIBUTING.md, "Packages and layers").

Walks the ast of every module under ``metricnet_data`` (no import is executed) and builds the module import
graph, counting imports inside functions too: a lazy import still ties the two modules together. Fails on

- any circle between modules,
- any import from a package to one in a higher layer (``LAYERS`` below, the rule of CONTRIBUTING.md),
- a package or top-level module that no layer names (place a new one explicitly),
- a private name (``_x``) imported from, or read off, another module: shared helpers are public.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "metricnet_data"

# lowest first; a module may import from its own layer or any lower one, never a higher one
LAYERS = [
    {"metricnet_data", "core", "config", "progress"},  # foundations: pure math, configuration, console
    {"store", "ray_executor"},  # format v1 on disk (layout, shards, builder, verify, feature caches), Ray plumbing
    {"sources", "sim", "models"},  # dataset readers, the simulator and synthesis, networks and their loading
    {"training"},  # datasets for training, the trainer, fine-tuning, feature-cache building
    {"evaluation", "report"},  # closed-loop evaluation and benchmarks, dataset and run reports
    {"cli", "demo"},  # the command line and the demo
]
LAYER_OF = {name: i for i, names in enumerate(LAYERS) for name in names}


def _modules() -> dict[str, Path]:
    mods = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


MODULES = _modules()


def _target(mod: str, path: Path, node: ast.ImportFrom) -> str | None:
    if not node.level:
        return node.module
    base = mod.split(".")
    if path.name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(mod: str, path: Path):
    """(imported module, line, private names imported) for every import of a metricnet_data module in ``mod``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "metricnet_data":
                    yield a.name, node.lineno, []
        elif isinstance(node, ast.ImportFrom):
            t = _target(mod, path, node)
            if not t or t.split(".")[0] != "metricnet_data":
                continue
            for a in node.names:
                sub = f"{t}.{a.name}"
                if sub in MODULES:  # from package import submodule
                    yield sub, node.lineno, []
                else:
                    yield t, node.lineno, [a.name] if a.name.startswith("_") and not a.name.startswith("__") else []


def _graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in _imports(m, p) if t in MODULES and t != m} for m, p in MODULES.items()}


def _layer(mod: str) -> int | None:
    parts = mod.split(".")
    return LAYER_OF.get(parts[1] if len(parts) > 1 else parts[0])


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_walk_sees_the_package():
    # guards the test itself: a walk that found nothing would pass everything below
    g = _graph()
    assert len(MODULES) > 50
    assert "metricnet_data.models.nomad.model" in g["metricnet_data.models.nomad.flownav"]
    assert "metricnet_data.store.layout" in g["metricnet_data.store.builder"]
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_package_has_a_layer():
    unplaced = sorted(m for m in MODULES if _layer(m) is None)
    assert not unplaced, (f"{unplaced}: not in any layer of tests/test_structure.py LAYERS; add the package to the "
                          "layer it belongs to (and to the map in docs/CONTRIBUTING.md)")


def test_no_import_circles():
    circles = _circles(_graph())
    assert not circles, ("modules that import each other (directly or round a loop, lazy imports included): "
                         f"{circles}; move what both need into a module of its own that both import")


def test_no_import_up_the_layers():
    bad = []
    for m, p in MODULES.items():
        for t, line, _ in _imports(m, p):
            lm, lt = _layer(m), _layer(t)
            if lm is not None and lt is not None and lt > lm:
                bad.append(f"{p.relative_to(ROOT)}:{line}: {m} (layer {lm}) imports {t} (layer {lt})")
    assert not bad, "imports from a lower layer to a higher one:\n" + "\n".join(bad)


def test_no_private_names_across_modules():
    bad = []
    for m, p in MODULES.items():
        for t, line, private in _imports(m, p):
            if private and t != m:
                bad.append(f"{p.relative_to(ROOT)}:{line}: imports {private} from {t}")
        tree = ast.parse(p.read_text())
        aliases = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (_target(m, p, node) or "").startswith("metricnet_data"):
                t = _target(m, p, node)
                aliases.update(a.asname or a.name for a in node.names if f"{t}.{a.name}" in MODULES)
            elif isinstance(node, ast.Import):
                aliases.update(a.asname for a in node.names if a.asname and a.name.startswith("metricnet_data"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{p.relative_to(ROOT)}:{node.lineno}: reads {node.value.id}.{node.attr}")
    assert not bad, "private names used outside their module (make them public where they live):\n" + "\n".join(bad)


@pytest.mark.parametrize("old, new, names", [
    ("metricnet_data.training.features", "metricnet_data.store.feature_cache", ["FeatureSpec", "FeatureStore",
                                                                                  "cache_dir", "verify_caches"]),
    ("metricnet_data.training.features", "metricnet_data.models.encoders.frame_encoder", ["FrameEncoder"]),
    ("metricnet_data.store.builder", "metricnet_data.store.units", ["convert_unit", "commit_unit", "run_unit"]),
    ("metricnet_data.store.builder", "metricnet_data.store.source_files", ["Source", "file_digest", "open_regular"]),
    ("metricnet_data.sources.jpeg", "metricnet_data.core.jpeg", ["decode", "decodes"]),
    ("metricnet_data.sources.validate", "metricnet_data.store.layout", ["check_name"]),
    ("metricnet_data.sim.synth", "metricnet_data.sim.recording", ["encode_depth", "encode_jpeg", "ROBOT"]),
])
def test_moved_names_are_still_importable_from_their_old_module(old, new, names):
    import importlib

    a, b = importlib.import_module(old), importlib.import_module(new)
    for n in names:
        assert getattr(a, n) is getattr(b, n), f"{old}.{n} is not {new}.{n}"


# calls only metricnet_data/core/untrusted.py may make (every other reader of untrusted input goes through it)
UNTRUSTED_ONLY = {
    "torch.load": "core.untrusted.torch_load",
    "safe_open": "core.untrusted.safetensors_shapes",
    "safetensors.safe_open": "core.untrusted.safetensors_shapes",
    "load_file": "core.untrusted.safetensors_load",
    "safetensors.torch.load_file": "core.untrusted.safetensors_load",
    "yaml.load": "core.untrusted.yaml_loads / yaml_file",
    "yaml.safe_load": "core.untrusted.yaml_loads / yaml_file",
    "yaml.full_load": "core.untrusted.yaml_loads / yaml_file",
    "yaml.unsafe_load": "core.untrusted.yaml_loads / yaml_file",
    "yaml.load_all": "core.untrusted.yaml_loads / yaml_file",
    "yaml.safe_load_all": "core.untrusted.yaml_loads / yaml_file",
    "h5py.File": "core.untrusted.h5_open (or store.shard_reader.open_shard)",
    "pickle.load": "the restricted unpickler (sources.gnm)",
    "pickle.loads": "the restricted unpickler (sources.gnm)",
}
# (module file, call): the few calls that are not reads of untrusted input
UNTRUSTED_ALLOW = {
    ("metricnet_data/store/shard_writer.py", "h5py.File"),  # creates a new shard ("w")
}


def _dotted(node) -> str | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return None


def _guarded_calls(tree) -> list[tuple[int, str]]:
    return [(n.lineno, name) for n in ast.walk(tree) if isinstance(n, ast.Call)
            and (name := _dotted(n.func)) in UNTRUSTED_ONLY]


def test_untrusted_input_goes_through_one_module():
    bad = []
    for m, p in MODULES.items():
        rel = p.relative_to(ROOT).as_posix()
        if rel == "metricnet_data/core/untrusted.py":
            continue
        for line, name in _guarded_calls(ast.parse(p.read_text())):
            if (rel, name) not in UNTRUSTED_ALLOW:
                bad.append(f"{rel}:{line}: {name}(...); use {UNTRUSTED_ONLY[name]}")
    assert not bad, "untrusted input read outside metricnet_data/core/untrusted.py:\n" + "\n".join(bad)


def test_the_untrusted_guard_sees_a_call():
    # guards the test above: the scan must see these calls, and not a mention in a docstring
    src = '"""torch.load(x)"""\nimport torch, yaml\nw = torch.load(p, weights_only=True)\ny = yaml.safe_load(t)\n'
    assert [n for _, n in _guarded_calls(ast.parse(src))] == ["torch.load", "yaml.safe_load"]


# the modules that may compare a model kind string: the registry of model kinds and its training side
KIND_REGISTRY = {"metricnet_data/models/kinds.py", "metricnet_data/training/kinds.py"}


def _model_kind_names() -> set[str]:
    from metricnet_data.models.kinds import KINDS

    return set(KINDS)


def _mentions_kind(node) -> bool:
    """``kind``, ``x.kind``, ``x["kind"]``, ``x.get("kind")`` and names ending in ``_kind``."""
    if isinstance(node, ast.Name):
        return node.id == "kind" or node.id.endswith("_kind")
    if isinstance(node, ast.Attribute):
        return node.attr == "kind" or node.attr.endswith("_kind")
    if isinstance(node, ast.Subscript):
        return isinstance(node.slice, ast.Constant) and node.slice.value == "kind"
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
        return bool(node.args) and isinstance(node.args[0], ast.Constant) and node.args[0].value == "kind"
    return False


def _names_a_kind(node, names: set[str]) -> bool:
    if isinstance(node, ast.Constant):
        return node.value in names
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return any(_names_a_kind(e, names) for e in node.elts)
    return False


def kind_branches(tree, names: set[str]) -> list[int]:
    """Lines comparing a model kind (``kind == "scalenet"``, ``meta["kind"] in ("nomad", ...)``) to a kind string."""
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Compare):
            sides = [n.left, *n.comparators]
            if any(_mentions_kind(s) for s in sides) and any(_names_a_kind(s, names) for s in sides):
                out.append(n.lineno)
    return out


def test_no_model_kind_branch_outside_the_registry():
    """What a model kind needs is in its registry entry (models/kinds.py, training/kinds.py): no other module
    compares a kind string."""
    names = _model_kind_names()
    bad = [f"{p.relative_to(ROOT)}:{line}" for m, p in MODULES.items()
           if str(p.relative_to(ROOT)) not in KIND_REGISTRY
           for line in kind_branches(ast.parse(p.read_text()), names)]
    assert not bad, "model-kind branches outside the kinds registry (add a field to the kind's entry):\n" + \
        "\n".join(bad)


@pytest.mark.parametrize("src", ['if kind == "scalenet":\n    pass', 'x = 1 if meta["kind"] != "nomad" else 2',
                                 'ok = h.kind in ("nomad", "flownav")', 'ok = "flownav" == meta.get("kind")',
                                 'ok = policy_kind == "nomad"'])
def test_the_kind_branch_guard_sees_a_planted_branch(src):
    assert kind_branches(ast.parse(src), _model_kind_names()) == [1]
    assert not kind_branches(ast.parse('if kind == "room":\n    pass'), _model_kind_names())
