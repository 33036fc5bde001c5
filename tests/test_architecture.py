"""The house rules of docs/ARCHITECTURE.md, checked on the source: no import circle, and
dependencies that point one way (CLI → pipelines → {federation, replay, report} → driver
model → sim).

Imports are read from the AST, so an import inside a function (a lazy import) counts as
much as one at the top of a module.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "federated", "benchmarks", "studies")


def module_files(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """{dotted module name: file} of every module below ``root``'s ``packages``."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def import_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    """{module: modules of the tree it imports}. ``from a.b import c`` is an edge to
    ``a.b.c`` when that is a module of the tree, else to ``a.b``; relative imports resolved."""
    modules = module_files(root, packages)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_package else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
            for target in targets:
                while target and target not in modules:  # `import a.b.c` of a non-module attribute
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [m0, m1, ..., m0], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_no_import_circle_in_the_tree():
    graph = import_graph(REPO)
    assert len(graph) > 50  # the walk found the tree
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_a_planted_circle_is_found(tmp_path):
    pkg = tmp_path / "federated"
    (pkg / "room").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "room" / "__init__.py").write_text("")
    (pkg / "room" / "a.py").write_text("from federated.room import b\n")
    (pkg / "room" / "b.py").write_text("def f():\n    from . import c\n")  # lazy and relative: still an edge
    (pkg / "room" / "c.py").write_text("import federated.room.a\n")
    (pkg / "d.py").write_text("from federated.room.a import something\n")
    graph = import_graph(tmp_path, packages=("federated",))
    assert graph["federated.d"] == {"federated.room.a"}
    cycle = find_cycle(graph)
    assert cycle is not None and set(cycle) == {"federated.room.a", "federated.room.b", "federated.room.c"}
    (pkg / "room" / "c.py").write_text("import os\n")
    assert find_cycle(import_graph(tmp_path, packages=("federated",))) is None


# The layers, top to bottom; a module may import only from its own layer or below.
LAYERS = (
    ("benchmarks", "studies"),  # studies: one-off measurements over the product, which never imports them
    ("federated.__main__",),
    ("federated.pipelines", "federated.api"),  # api: the library functions over the federation and the model
    ("federated.federation", "federated.replay", "federated.report"),
    ("federated.config",),
    ("federated.model",),
    ("federated.data", "federated.records", "federated.outputs", "federated.registry"),
    ("sim",),
)


def layer_of(module: str) -> int:
    for rank, prefixes in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return rank
    raise AssertionError(f"{module} belongs to no layer of LAYERS: add it")


def room_of(module: str) -> str:
    return next(p for prefixes in LAYERS for p in prefixes if module == p or module.startswith(p + "."))


def test_dependencies_point_down():
    graph = import_graph(REPO)
    wrong = []
    for module, targets in graph.items():
        if module in ("federated", "federated.__init__"):
            continue
        for target in targets:
            if target == "federated":
                continue
            up = layer_of(target) < layer_of(module)
            sideways = (layer_of(target) == layer_of(module) and room_of(target) != room_of(module)
                        and not module.startswith("benchmarks"))
            if up or sideways:
                wrong.append(f"{module} -> {target}")
    assert not wrong, "imports against the layering:\n" + "\n".join(sorted(wrong))


def test_sim_never_imports_federated():
    graph = import_graph(REPO)
    assert not [(m, t) for m, ts in graph.items() if m.startswith("sim") for t in ts if t.startswith("federated")]


# The rooms of the driver model, top to bottom: a module imports from its own room or below.
MODEL_ROOMS = (
    ("federated.model.families",),  # the model families: what a vehicle's model is and how it trains (plug-in door)
    ("federated.model.selection",),  # choices on training data: the residual scale, recalibration
    ("federated.model.evaluation",),  # rollouts and scores of any model
    ("federated.model.driver_model",),  # the protocol and the files of every kind
    ("federated.model.kinds",),  # the GP driver model, its law prior mean, the calibrated laws
    ("federated.model.gp",),  # the Gaussian process and Algorithm 2
    ("federated.model.features", "federated.model.params", "federated.model.folds"),
)
SIM_ROOMS = ("base", "config", "sumo", "datasets", "recorded", "traffic")


def rank_in(rooms, module: str) -> int:
    for rank, prefixes in enumerate(rooms):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return rank
    raise AssertionError(f"{module} belongs to no room: add it")


def test_model_rooms_point_down():
    graph = import_graph(REPO)
    model = {m: ts for m, ts in graph.items() if m.startswith("federated.model.")}
    assert len(model) > 20
    wrong = [f"{m} -> {t}" for m, ts in model.items() for t in ts
             if t.startswith("federated.model.") and rank_in(MODEL_ROOMS, t) < rank_in(MODEL_ROOMS, m)]
    assert not wrong, "imports against the driver model's rooms:\n" + "\n".join(sorted(wrong))


def test_sim_lives_in_rooms_with_its_base_at_the_bottom():
    """Every sim module but the package's doors (``sim``, ``sim.__main__``, ``sim.api``) and the
    string-stability analysis sits in a room; ``sim.base`` (atomic writes, the CLI contract, text
    files: what the whole project uses) imports nothing else of the project."""
    graph = import_graph(REPO)
    loose = sorted(m for m in graph if m.startswith("sim.") and m.split(".")[1] not in SIM_ROOMS
                   and m not in ("sim.__main__", "sim.api", "sim.stability"))
    assert not loose, f"sim modules outside the rooms {SIM_ROOMS}: {loose}"
    up = sorted(f"{m} -> {t}" for m, ts in graph.items() if m.startswith("sim.base") for t in ts
                if not t.startswith("sim.base"))
    assert not up, "sim.base imports the project:\n" + "\n".join(up)


# sim's rooms, bottom first (SIM_ROOMS); its doors and the string-stability analysis stand above them all
SIM_DOORS = ("sim", "sim.__main__", "sim.api", "sim.stability")


def sim_room_of(module: str) -> int:
    """The rank of ``module``'s room in :data:`SIM_ROOMS` (bottom 0); the doors rank above every room."""
    if module in SIM_DOORS:
        return len(SIM_ROOMS)
    room = module.split(".")[1] if module.startswith("sim.") else ""
    if room not in SIM_ROOMS:
        raise AssertionError(f"{module} belongs to no room of SIM_ROOMS: add it")
    return SIM_ROOMS.index(room)


def sim_room_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import of a sim room's module that points up (to a higher room or a door) or sideways (to another
    room of the same rank: none while the rooms form one line, but a rank holding two would show it)."""
    wrong = []
    for module, targets in graph.items():
        if not module.startswith("sim.") or module in SIM_DOORS:
            continue
        for target in targets:
            if not (target == "sim" or target.startswith("sim.")):
                continue
            own, other = sim_room_of(module), sim_room_of(target)
            if other > own or (other == own and target.split(".")[:2] != module.split(".")[:2]):
                wrong.append(f"{module} -> {target}")
    return sorted(wrong)


def test_sim_rooms_point_down():
    """base < config < sumo < datasets < recorded < traffic: a sim module imports from its own room or below, lazy
    imports included; the config reader finds the tables of the rooms above by name (sim.config.tables)."""
    graph = import_graph(REPO)
    assert sum(m.startswith("sim.") for m in graph) > 40
    wrong = sim_room_violations(graph)
    assert not wrong, "imports against sim's rooms (base < config < sumo < datasets < recorded < traffic):\n" + \
        "\n".join(wrong)


def test_a_planted_upward_sim_import_is_found(tmp_path):
    pkg = tmp_path / "sim"
    for room in ("config", "sumo", "recorded"):
        (pkg / room).mkdir(parents=True)
        (pkg / room / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("from sim import api\n")  # a door imports anything
    (pkg / "api.py").write_text("from sim.recorded import spec\n")
    (pkg / "config" / "experiment.py").write_text("def load():\n    from sim.recorded.spec import parse\n")  # lazy: up
    (pkg / "sumo" / "engine.py").write_text("from ..config import experiment\n")  # relative: down
    (pkg / "sumo" / "batch.py").write_text("import sim.api\n")  # a door: up
    (pkg / "recorded" / "spec.py").write_text("from sim.config.experiment import load\nfrom sim.sumo import engine\n")
    graph = import_graph(tmp_path, packages=("sim",))
    assert graph["sim.sumo.engine"] == {"sim.config.experiment"}
    assert sim_room_violations(graph) == ["sim.config.experiment -> sim.recorded.spec", "sim.sumo.batch -> sim.api"]


def test_the_config_tables_name_parsers_of_the_rooms_above_config():
    """What sim.config.tables names by string (no import edge the walk above could see) exists, in a room above
    config: the table's own room."""
    from sim.config.tables import CLASS_MODELS, TABLES, resolve

    owners = {"recorded": "recorded", "network": "traffic", "fleet": "datasets", "platoons": "datasets",
              "sumo": "sumo"}
    targets = [(name, t.parse) for name, t in TABLES.items()] + [(name, t.datasets) for name, t in TABLES.items()
                                                                  if t.datasets] + list(CLASS_MODELS.items())
    assert {name for name, _ in targets} == set(owners)
    modules = module_files(REPO, packages=("sim",))
    for name, target in targets:
        module = target.partition(":")[0]
        assert module in modules, target
        assert module.split(".")[1] == owners[name], target
        assert sim_room_of(module) > SIM_ROOMS.index("config"), target
        assert callable(resolve(target)), target


def test_no_private_name_is_imported_across_modules():
    """``from a.b import _x`` of a module of the tree: a private name another module depends on should be public."""
    modules = module_files(REPO)
    wrong = []
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
                wrong += [f"{name}: from {node.module} import {a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    assert not wrong, "private names imported across modules:\n" + "\n".join(sorted(wrong))


def test_the_longest_first_hint_names_test_files_that_exist():
    """conftest.LONGEST_FIRST orders `make test`; a renamed file would silently drop to the end."""
    from conftest import LONGEST_FIRST

    tests = Path(__file__).resolve().parent
    assert len(set(LONGEST_FIRST)) == len(LONGEST_FIRST)
    assert [name for name in LONGEST_FIRST if not (tests / name).is_file()] == []
