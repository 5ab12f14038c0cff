"""The package's import structure (docs/CONTRIBUTING.md, "Packages and layers").

Walks the ast of every module under ``metricnet_data`` (no import is executed) and builds the module import
graph, counting imports inside functions too: a lazy import still ties the two modules together. Fails on

- any circle between modules,
- any import from a package to one in a higher layer (``LAYERS`` below, the rule of CONTRIBUTING.md),
- a package or top-level module that no layer names (place a new one explicitly),
- a private name (``_x``) imported from, or read off, another module: shared helpers are public,
- a name a module imports and never uses (a re-export), or a caller importing a name through a module that does
  not define it: each name is imported from where it lives.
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
    {"store", "executor"},  # format v1 on disk (layout, shards, builder, verify, feature caches); the executor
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


# the public entry points a module offers without defining them: the models package's loading API
# (docs/CONTRIBUTING.md, "Foundation API"); a module that declares ``__all__`` offers what it lists
PUBLIC_API = {"metricnet_data.models"}


def _top_statements(body):
    """The module-level statements of ``body``, those under a top-level ``if`` / ``try`` / ``with`` included."""
    for s in body:
        yield s
        if isinstance(s, (ast.If, ast.Try, ast.With)):
            for part in (s.body, getattr(s, "orelse", []), getattr(s, "finalbody", []),
                         *[h.body for h in getattr(s, "handlers", [])]):
                yield from _top_statements(part)


def _declared_all(tree) -> set[str]:
    for s in _top_statements(tree.body):
        if isinstance(s, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in s.targets):
            return {e.value for e in ast.walk(s.value) if isinstance(e, ast.Constant) and isinstance(e.value, str)}
    return set()


def _reexports(tree) -> list[tuple[int, str]]:
    """(line, name) of each name a module imports at its top level and never reads itself: a name it imports
    only for others to import from it. ``__future__`` imports and names listed in ``__all__`` are not counted."""
    read = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | _declared_all(tree)
    out = []
    for s in _top_statements(tree.body):
        if isinstance(s, ast.Import):
            out += [(s.lineno, a.asname or a.name.split(".")[0]) for a in s.names]
        elif isinstance(s, ast.ImportFrom) and s.module != "__future__":
            out += [(s.lineno, a.asname or a.name) for a in s.names if a.name != "*"]
    return [(line, name) for line, name in out if name not in read]


def _defined(tree) -> set[str]:
    """The names a module defines itself at its top level (functions, classes, assignments; not imports)."""
    names = set()
    for s in _top_statements(tree.body):
        if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(s.name)
        elif isinstance(s, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for t in (s.targets if isinstance(s, ast.Assign) else [s.target]):
                names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
    return names | _declared_all(tree)


def _imported_from_elsewhere(mod: str, path: Path, defined: dict[str, set[str]]) -> list[tuple[int, str, str]]:
    """(line, name, module) of each ``from module import name`` in ``mod`` whose module does not define the name
    (it imports it from its real home): the caller should import it from that home."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if not isinstance(node, ast.ImportFrom):
            continue
        t = _target(mod, path, node)
        if t not in defined or t in PUBLIC_API:
            continue
        out += [(node.lineno, a.name, t) for a in node.names
                if a.name != "*" and f"{t}.{a.name}" not in MODULES and a.name not in defined[t]]
    return out


def _callers() -> dict[str, Path]:
    """The package's modules and the test and benchmark files that import from it (by a dotted name)."""
    out = dict(MODULES)
    for folder in ("tests", "benchmarks"):
        for p in sorted((ROOT / folder).rglob("*.py")):
            out[".".join(p.relative_to(ROOT).with_suffix("").parts)] = p
    return out


def test_no_module_reexports_a_name():
    bad = []
    for m, p in MODULES.items():
        if m in PUBLIC_API:
            continue
        bad += [f"{p.relative_to(ROOT)}:{line}: imports {name} and never uses it"
                for line, name in _reexports(ast.parse(p.read_text(), filename=str(p)))]
    assert not bad, ("a module imports names only for others to import from it (import each name from the "
                     "module that defines it, and delete the import here):\n" + "\n".join(bad))


def test_callers_import_each_name_from_where_it_lives():
    defined = {m: _defined(ast.parse(p.read_text(), filename=str(p))) for m, p in MODULES.items()}
    bad = [f"{p.relative_to(ROOT)}:{line}: imports {name} from {t}, which does not define it"
           for m, p in _callers().items() for line, name, t in _imported_from_elsewhere(m, p, defined)]
    assert not bad, "names imported through a module that only imports them:\n" + "\n".join(bad)


def test_the_reexport_guards_see_a_planted_violation(tmp_path):
    planted = ast.parse("from __future__ import annotations\nimport json\nfrom .a import used, shown\n"
                        "__all__ = ['listed']\nfrom .b import listed\n\ndef f():\n    return used\n")
    assert [name for _, name in _reexports(planted)] == ["json", "shown"]
    assert _reexports(ast.parse("import numpy as np\nx = np.zeros(1)\n")) == []
    caller = tmp_path / "caller.py"
    caller.write_text("from metricnet_data.training.loop import train, resolve_config\n")
    defined = {"metricnet_data.training.loop": _defined(ast.parse((PKG / "training" / "loop.py").read_text()))}
    assert _imported_from_elsewhere("caller", caller, defined) == [
        (1, "resolve_config", "metricnet_data.training.loop")]
    caller.write_text("from metricnet_data.models import load_policy\n")
    assert _imported_from_elsewhere("caller", caller, {"metricnet_data.models": set()}) == []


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


def test_command_modules_are_thin():
    """A command module parses options, calls one library function and prints its result: at most 150 lines
    (the logic lives in the library, where a Python caller gets the same checks)."""
    lines = {p.name: len(p.read_text().splitlines()) for p in sorted((PKG / "cli").glob("*.py"))}
    long = {name: n for name, n in lines.items() if n > 150}
    assert not long, f"command modules over 150 lines: {long}; move their logic into the library"


# ---------------------------------------------------------------------------------------------------------
# One home per parameter: the robot radius and T_W live in core/robot.py, NoMaD's fallback action statistics in
# core/normalization.py; everywhere else reads them from there
PARAMETER_HOMES = {
    "the robot radius": "metricnet_data/core/robot.py",
    "T_W": "metricnet_data/core/robot.py",
    "the action statistics": "metricnet_data/core/normalization.py",
}
_RADIUS_NAME = ("robot_radius", "robot_radius_m")
_TW_NAME = ("target_index", "tw", "metricnav_velocity", "metricnav_velocity_tw", "metricnav_velocity_target_index")


def _number(node):
    """The value of a numeric literal (a negated one too), else None; bools are not numbers here."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _number(node.operand)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return node.value
    return None


def _param_of(name) -> str | None:
    """Which parameter a name or key (``robot_radius``, ``target_index``, ``cfg.tw``, ...) stands for."""
    if isinstance(name, ast.Attribute):
        name = name.attr
    elif isinstance(name, ast.Name):
        name = name.id
    elif isinstance(name, ast.Subscript) and isinstance(name.slice, ast.Constant):
        name = name.slice.value
    elif isinstance(name, ast.Constant):
        name = name.value
    if not isinstance(name, str):
        return None
    if name in _RADIUS_NAME:
        return "the robot radius"
    if name in _TW_NAME:
        return "T_W"
    return None


def parameter_literals(tree) -> list[tuple[int, str]]:
    """(line, parameter) for each numeric literal that sets the robot radius, T_W or the action statistics: the
    radius's value anywhere, the statistics' (min, max) pairs anywhere, and any number bound to a radius or T_W
    name (a default, a field, an assignment, a keyword, a ``.get(key, N)`` fallback, a dict entry, a method call
    on ``x["target_index"]``)."""
    from metricnet_data.core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
    from metricnet_data.core.robot import ROBOT_RADIUS_M

    stats = {tuple(NOMAD_DELTA_MIN), tuple(NOMAD_DELTA_MAX)}
    out = []

    def bound(target, value, line):
        p = _param_of(target)
        if p is not None and _number(value) is not None:
            out.append((line, p))

    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and type(n.value) is float and n.value == ROBOT_RADIUS_M:
            out.append((n.lineno, "the robot radius"))
        elif isinstance(n, (ast.Tuple, ast.List)) and n.elts:
            vals = tuple(_number(e) for e in n.elts)
            if None not in vals and vals in stats:
                out.append((n.lineno, "the action statistics"))
        elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = n.args
            pos = a.posonlyargs + a.args
            for arg, d in zip(pos[len(pos) - len(a.defaults):], a.defaults):
                bound(ast.Name(arg.arg), d, d.lineno)
            for arg, d in zip(a.kwonlyargs, a.kw_defaults):
                if d is not None:
                    bound(ast.Name(arg.arg), d, d.lineno)
        elif isinstance(n, ast.AnnAssign) and n.value is not None:
            bound(n.target, n.value, n.lineno)
        elif isinstance(n, ast.Assign):
            for t in n.targets:
                bound(t, n.value, n.lineno)
        elif isinstance(n, ast.Dict):
            for k, v in zip(n.keys, n.values):
                if k is not None:
                    bound(k, v, v.lineno)
        elif isinstance(n, ast.Call):
            for kw in n.keywords:
                if kw.arg is not None:
                    bound(ast.Name(kw.arg), kw.value, kw.value.lineno)
            f = n.func
            if isinstance(f, ast.Attribute) and f.attr == "get" and len(n.args) == 2:
                bound(n.args[0], n.args[1], n.lineno)  # mapping.get("target_index", 3)
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Subscript) and n.args:
                bound(f.value, n.args[0], n.lineno)  # df["target_index"].fillna(3)
            if n.args:  # a command-line option's default: typer.Option(3, "--target-index")
                for flag in n.args[1:]:
                    if isinstance(flag, ast.Constant) and isinstance(flag.value, str) and flag.value.startswith("--"):
                        bound(ast.Constant(flag.value[2:].replace("-", "_")), n.args[0], n.lineno)
    return sorted(set(out))


def test_no_parameter_literal_outside_its_home():
    bad = []
    for m, p in MODULES.items():
        rel = p.relative_to(ROOT).as_posix()
        for line, what in parameter_literals(ast.parse(p.read_text())):
            if PARAMETER_HOMES[what] != rel:
                bad.append(f"{rel}:{line}: a numeric literal for {what}; read it from {PARAMETER_HOMES[what]}")
    assert not bad, "parameters typed outside their home:\n" + "\n".join(bad)


@pytest.mark.parametrize("src, what", [
    ("def f(x, robot_radius=0.2): ...", "the robot radius"),
    ("r = 0.17", "the robot radius"),
    ("class C:\n    robot_radius_m: float = 0.25", "the robot radius"),
    ("nav = {'robot_radius_m': 0.3}", "the robot radius"),
    ("w = World(ep, robot_radius=0.25)", "the robot radius"),
    ("def f(g, c, default=3, metricnav_velocity=1): ...\ndef g(*, target_index=3): ...", "T_W"),
    ("@dataclass\nclass R:\n    target_index: int = 3", "T_W"),
    ("tw = int(row.get('target_index', 3))", "T_W"),
    ("df['target_index'] = df['target_index'].fillna(3)", "T_W"),
    ("cfg = ControlConfig(target_index=1)", "T_W"),
    ("tw: int = typer.Option(3, '--target-index', help='T_W')", "T_W"),
    ("m: int = typer.Option(1, '--metricnav-velocity-target-index')", "T_W"),
    ("def b(kind, cfg, delta_min=(-2.5, -4.0), delta_max=(5.0, 4.0)): ...", "the action statistics"),
    ("meta = {'delta_min': [-2.5, -4.0]}", "the action statistics"),
])
def test_the_parameter_guard_sees_a_planted_literal(src, what):
    # guards the test above: each of these, planted in a module, is found (and a docstring's mention is not)
    found = parameter_literals(ast.parse('"""robot_radius=0.17, target_index=3"""\n' + src))
    assert what in {w for _, w in found}, (src, found)


def test_the_parameter_guard_leaves_other_numbers_alone():
    src = ("reach_radius = 0.5\ngoal_offset = 3\ndef f(x, horizon=8, window=12): ...\nt = (0.0, 1.0)\n"
           "g = d.get('margin_m', 0.05)\nr = ROBOT_RADIUS_M\ndef h(target_index=TARGET_INDEX): ...\n")
    assert parameter_literals(ast.parse(src)) == []


# the dataset contracts (store/dataset.py): only `store` makes a shard's path or reads a manifest; every other
# package asks `store.open_dataset(root)`, whose shard list is the manifest's
STORE = "metricnet_data/store/"
MANIFEST_READERS = {"read_manifest_checked", "manifest_problems", "read_dataset"}
READ_CALLS = {"read_text", "read_bytes", "open", "json_file", "load", "loads", "open_regular"}


def _scopes(tree):
    """The module body and each function, as (node, nodes inside it but not inside a nested function)."""
    def own(scope):
        out, todo = [], list(ast.iter_child_nodes(scope))
        while todo:
            n = todo.pop()
            out.append(n)
            if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                todo.extend(ast.iter_child_nodes(n))
        return out

    yield tree, own(tree)
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            yield n, own(n)


def _shard_paths(tree) -> list[tuple[int, str]]:
    """Where a module makes a shard's path itself: a ``part-*.h5`` name, ``<root> / "shards"``, the layout's
    ``shards_dir`` / ``shard`` / ``shard_record``, or ``DatasetLayout`` imported."""
    bad = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and "part-" in n.value and ".h5" in n.value:
            bad.append((n.lineno, f"the shard file name {n.value!r}"))
        elif isinstance(n, ast.JoinedStr) and any(isinstance(v, ast.Constant) and "part-" in str(v.value)
                                                  for v in n.values):
            bad.append((n.lineno, "a shard file name built in an f-string"))
        elif (isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div) and isinstance(n.right, ast.Constant)
              and n.right.value == "shards"):
            bad.append((n.lineno, '<root> / "shards"'))
        elif isinstance(n, ast.Attribute) and n.attr in ("shards_dir", "shard_record"):
            bad.append((n.lineno, f".{n.attr}"))
        elif isinstance(n, (ast.ImportFrom, ast.Import)) and any(a.name == "DatasetLayout" for a in n.names):
            bad.append((n.lineno, "DatasetLayout imported"))
    return bad


def _manifest_reads(tree) -> list[tuple[int, str]]:
    """Where a module reads a manifest itself: a store manifest reader imported, or a function (or the module
    body) that names ``manifest.json`` and reads a file."""
    bad = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and any(a.name in MANIFEST_READERS for a in n.names):
            bad.append((n.lineno, "a manifest reader of store imported: "
                        + ", ".join(a.name for a in n.names if a.name in MANIFEST_READERS)))
    for scope, nodes in _scopes(tree):
        named = [n for n in nodes if isinstance(n, ast.Constant) and n.value == "manifest.json"]
        reads = [n for n in nodes if isinstance(n, ast.Call) and (
            (isinstance(n.func, ast.Attribute) and n.func.attr in READ_CALLS)
            or (isinstance(n.func, ast.Name) and n.func.id in READ_CALLS))]
        if named and reads:
            bad.append((named[0].lineno, "manifest.json read"))
    return bad


def test_only_store_makes_shard_paths():
    bad = [f"{p.relative_to(ROOT).as_posix()}:{line}: {what}" for m, p in MODULES.items()
           if not p.relative_to(ROOT).as_posix().startswith(STORE)
           for line, what in _shard_paths(ast.parse(p.read_text()))]
    assert not bad, ("a shard path made outside store (a dataset's shards are the manifest's: use "
                     "store.open_dataset(root) and its shard_names / shard_path / poses / reader):\n" + "\n".join(bad))


def test_only_store_reads_a_manifest():
    bad = [f"{p.relative_to(ROOT).as_posix()}:{line}: {what}" for m, p in MODULES.items()
           if not p.relative_to(ROOT).as_posix().startswith(STORE)
           for line, what in _manifest_reads(ast.parse(p.read_text()))]
    assert not bad, ("a manifest read outside store (use store.open_dataset(root): its manifest, content_digest, "
                     "split_groups, manifest_sha256):\n" + "\n".join(bad))


def test_the_dataset_guards_see_a_violation():
    # guards the two tests above: each planted violation is seen, and the ways store offers pass
    planted = '''
from pathlib import Path
import json
from metricnet_data.store.layout import DatasetLayout, read_manifest_checked

def shards(root):
    return sorted((Path(root) / "shards").glob("part-*.h5")) + [DatasetLayout(root).shards_dir / f"part-{0:05d}.h5"]

def cards(root):
    m = Path(root) / "manifest.json"
    return json.loads(m.read_text())
'''
    seen = [what for _, what in _shard_paths(ast.parse(planted))]
    assert sum("part-" in w for w in seen) == 1 and "a shard file name built in an f-string" in seen
    assert '<root> / "shards"' in seen and ".shards_dir" in seen and "DatasetLayout imported" in seen
    reads = [what for _, what in _manifest_reads(ast.parse(planted))]
    assert reads == ["a manifest reader of store imported: read_manifest_checked", "manifest.json read"]
    fine = '''
from metricnet_data.store.dataset import open_dataset

def cards(root, out):
    ds = open_dataset(root)
    done = (out / "manifest.json").exists()  # a marker, not a read
    return ds.content_digest, [tp.traj_id for name in ds.shard_names for tp in ds.poses(name)], done
'''
    assert not _shard_paths(ast.parse(fine)) and not _manifest_reads(ast.parse(fine))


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
