"""The library's import graph: layers, every import pointing down, no cycles.

Every import counts, also those inside functions. Layers, lowest first (a module may import
its own package and any lower layer; packages on the same layer never import each other):

    0 foundation  errors, paths, device, parallel, folders, safety, reports, __init__
    1 io          recordings: streams, bag, session, record, drivers, info, truth; the feature contract
    2 bodies      human/robot hand models, glove calibration, arm IK   | process: sync, quality, denoise, calibration
    3 sim         simulated rig, tasks, robot platform, env            | retarget: F_H, F_R, contact, arm, stage
    4 dataset     LeRobot v3.0 export, loader, normalisation           | figures: plots of recordings and stages
    5 models      visual anchor, encoders, losses, ACT
    6 train       pretraining, policy training                         | testing: synthetic data generators
    7 eval        closed-loop evaluation, representation metrics, paper figures
    8 apps        pipeline, reproduce, viewer, __main__
"""
from __future__ import annotations

import ast
from pathlib import Path

import dexvitac_lib

PKG_DIR = Path(dexvitac_lib.__file__).parent
RANK = {"foundation": 0, "io": 1, "bodies": 2, "process": 2, "sim": 3, "retarget": 3, "dataset": 4, "figures": 4,
        "models": 5, "train": 6, "testing": 6, "eval": 7, "apps": 8}
FOUNDATION = {"errors", "paths", "device", "parallel", "folders", "safety", "reports"}
APPS = {"pipeline", "reproduce", "viewer", "__main__"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG_DIR.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PKG_DIR.rglob("*.py")}


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in FOUNDATION:
        return "foundation"
    if parts[1] in APPS:
        return "apps"
    if parts[1] in RANK:
        return parts[1]
    raise AssertionError(f"module {module} is in no layer: add it to tests/test_layers.py")


def imports_of(path: Path) -> set[str]:
    """Every dexvitac_lib module ``path`` imports (module level or inside functions)."""
    mod = module_name(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("dexvitac_lib")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            if not base.startswith("dexvitac_lib"):
                continue
            for a in node.names:  # `from pkg import module` imports the module
                sub = f"{base}.{a.name}"
                out.add(sub if sub in MODULES else base)
    return {m for m in out if m != mod}


GRAPH = {m: imports_of(p) for m, p in MODULES.items()}


def test_every_module_has_a_layer():
    for m in MODULES:
        layer(m)


def test_imports_point_down():
    bad = []
    for m, deps in GRAPH.items():
        lm = layer(m)
        for d in deps:
            ld = layer(d)
            if ld != lm and d != "dexvitac_lib" and RANK[ld] >= RANK[lm]:
                bad.append(f"{m} ({lm}) imports {d} ({ld})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH.get(m, ())):
            if d not in GRAPH or d == "dexvitac_lib":
                continue
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)
