"""CONTRIBUTING.md's import rules, checked on the source: no import circle between the project's modules, and each
part imports only what it may (the robot-side client nothing of ours, the server no torch and no training)."""

from __future__ import annotations

import ast

from conftest import REPO

PACKAGES = ("client", "server", "training", "sim_robot", "devkit", "bench", "experiments")


def module_imports() -> dict[str, set[str]]:
    """Module -> the modules (ours and others, top-level and inside functions) it imports."""
    paths = {}
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            rel = p.relative_to(REPO)
            if "tests" in rel.parts or "build" in rel.parts:
                continue
            name = ".".join(rel.with_suffix("").parts)
            paths[name.removesuffix(".__init__")] = p
    out = {}
    for name, p in paths.items():
        found = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if p.name == "__init__.py" else name.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                subs = {f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in paths}
                found |= subs or {mod}
        out[name] = found
    return out


def test_no_import_circle():
    imports = module_imports()
    ours = {m: {i for i in found if i in imports and i != m} for m, found in imports.items()}
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(ours[m]):
            assert state.get(n) != 1, "import circle: " + " -> ".join([*path[path.index(n) :], n])
            if n not in state:
                visit(n, [*path, n])
        state[m] = 2

    for m in sorted(ours):
        if m not in state:
            visit(m, [m])


def test_each_part_imports_only_what_it_may():
    imports = module_imports()

    def tops(prefix: str) -> set[str]:
        return {i.split(".")[0] for m, found in imports.items() if m.split(".")[0] == prefix for i in found}

    assert not tops("client") & {"server", "training", "sim_robot", "devkit", "torch", "fastapi", "onnxruntime"}
    assert not tops("server") & {"training", "sim_robot", "devkit", "torch"}
    assert not tops("sim_robot") & {"training", "devkit", "torch"}
    assert not tops("training") & {"sim_robot", "devkit"}
    assert {
        i for m, found in imports.items() if m.startswith("sim_robot") for i in found if i.startswith("server")
    } <= {"server.launch"}
