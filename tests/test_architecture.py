"""The library's shape: data flows one way (no import cycles), and a concept lives in one place."""
import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "garnet_lib"


def _imports() -> dict[str, set[str]]:
    """``{module: {garnet_lib modules it imports}}`` from the source (relative and absolute imports)."""
    graph = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG.parent).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if mod.startswith("garnet_lib"):
                    deps.add(mod)
                    deps.update(f"{mod}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("garnet_lib"))
        graph[name] = deps
    modules = set(graph)
    return {m: {d for d in deps if d in modules and d != m} for m, deps in graph.items()}


def test_no_import_cycles():
    graph = _imports()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack + [m, d]))
            if d not in state:
                visit(d, stack + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_layers_import_downward_only():
    """config -> camera -> shapes/scenes -> render -> voxels -> data -> unproject -> models -> train
    -> metrics/evaluation -> reports and viz: a module never imports one of a later layer."""
    order = ["config", "utils", "evalcache", "progress", "camera", "shapes", "scenes", "render", "voxels", "rooms", "data",
             "unproject", "carving", "models", "checkpoints", "train", "metrics", "tables", "claims",
             "runcost", "evaluation", "segmentation",
             "experiments", "policy", "noise_study", "longer", "estimate", "crosskind", "readme", "viz_unproject", "viz", "testing"]
    rank = {f"garnet_lib.{m}": i for i, m in enumerate(order)}

    def layer(mod):
        parts = mod.split(".")
        return rank.get(".".join(parts[:2]))

    graph = _imports()
    unlisted = sorted(m for m in graph if m != "garnet_lib" and layer(m) is None)
    assert not unlisted, f"modules missing from the layer order (add them where they belong): {unlisted}"
    bad = []
    for m, deps in graph.items():
        for d in deps:
            if "garnet_lib" not in (m, d) and layer(d) > layer(m):
                bad.append(f"{m} imports {d}")
    assert not bad, bad


def test_voxels_does_not_import_the_renderer():
    assert "garnet_lib.render" not in _imports()["garnet_lib.voxels"]


def test_one_focal_length_and_one_projection():
    """The pinhole focal length ``(W/2) / tan(fov/2)`` is written once, in camera.py (the test
    references in testing.py recompute it on purpose, independently)."""
    pattern = re.compile(r"tan\(\s*(math\.radians|np\.deg2rad)")
    where = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py") if pattern.search(p.read_text()))
    assert where == ["camera.py", "testing.py"], where
    for name in ("unproject.py", "carving.py", "models/baselines.py"):
        tree = ast.parse((PKG / name).read_text())
        calls = {n.func.attr if isinstance(n.func, ast.Attribute) else getattr(n.func, "id", None)
                 for n in ast.walk(tree) if isinstance(n, ast.Call)}
        assert "project_normalized" in calls, f"{name} does not call camera.project_normalized"


def test_no_module_imports_another_modules_private_names():
    """What one module uses of another is public: no ``from .x import _name`` across modules."""
    bad = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("garnet_lib")):
                bad += [f"{path.relative_to(PKG)} imports {node.module}.{a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert not bad, bad


def test_pictures_only_draw():
    """viz draws what the library computed: it renders, voxelizes and runs no network itself."""
    computing = {"garnet_lib.render", "garnet_lib.voxels", "garnet_lib.shapes", "garnet_lib.scenes",
                 "garnet_lib.models", "garnet_lib.evaluation", "garnet_lib.train"}
    for mod in ("garnet_lib.viz", "garnet_lib.viz_unproject"):
        used = {d for d in _imports()[mod] if ".".join(d.split(".")[:2]) in computing}
        assert not used, f"{mod} imports {sorted(used)}"


def test_the_policy_package_imports_in_its_order():
    """env -> reinforce -> search -> exact -> notebook -> tables: a submodule never imports a later one."""
    order = ["env", "reinforce", "search", "exact", "notebook", "tables"]
    graph = _imports()
    subs = sorted(m for m in graph if m.startswith("garnet_lib.policy."))
    assert [m.rsplit(".", 1)[1] for m in subs] == sorted(order), f"unlisted policy modules: {subs}"
    bad = []
    for m in subs:
        mine = order.index(m.rsplit(".", 1)[1])
        for d in graph[m]:
            name = d.split(".")[2] if d.startswith("garnet_lib.policy.") else None
            if name in order and order.index(name) > mine:
                bad.append(f"{m} imports {d}")
    assert not bad, bad
