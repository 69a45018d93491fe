"""The layering the README promises, read from the source: the core is free of bpy and of everything outside itself,
the Blender layer is Blender code, and no modules import each other in a circle (lazy imports inside functions
included: a circle that only closes at run time is still a circle for whoever reads or moves the code)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ADDON = ROOT / "addon"
BLENDER_MODULES = {"bpy", "bmesh", "mathutils", "gpu", "gpu_extras", "bpy_extras", "addon_utils", "bl_math", "idprop"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in ADDON.rglob("*.py") if "__pycache__" not in p.parts}


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module this file imports, anywhere in it, as absolute names ('addon.core.capture.format', 'bpy')."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from package import submodule` imports the submodule, not (only) the package's __init__
            submodules = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
            found.update(submodules)
            if len(submodules) < len(node.names):
                found.add(target)
    return found


def test_the_core_imports_no_blender_module_and_nothing_outside_itself():
    modules = all_modules()
    offences = []
    for name, path in modules.items():
        if not name.startswith("addon.core"):
            continue
        for imported in imports_of(path, modules):
            top = imported.split(".")[0]
            if top in BLENDER_MODULES or (top == "addon" and not imported.startswith("addon.core")):
                offences.append(f"{name} imports {imported}")
    assert not offences, offences
    assert len([n for n in modules if n.startswith("addon.core.")]) > 25  # the walk found the core


def test_every_module_of_the_blender_layer_is_blender_code():
    """bpy-free code belongs in the core, where it can be tested and reused without Blender. A module counts as
    Blender code when it imports a Blender module itself or drives one of the layer's modules that does (the
    database build drives the skinning and silhouette engine)."""
    modules = all_modules()
    layer = {n: imports_of(p, modules) for n, p in modules.items() if n.startswith("addon.blender.")}
    blender = {n for n, imported in layer.items() if any(i.split(".")[0] in BLENDER_MODULES for i in imported)}
    grown = True
    while grown:
        more = {n for n, imported in layer.items() if n not in blender and imported & blender}
        blender |= more
        grown = bool(more)
    assert layer and not set(layer) - blender, sorted(set(layer) - blender)


def test_no_modules_of_the_addon_import_each_other_in_a_circle():
    modules = all_modules()
    graph = {n: {i for i in imports_of(p, modules) if i in modules and i != n} for n, p in modules.items()}
    # a package's __init__ importing its own submodules (the Blender layer registering its operators) is the
    # package being assembled, not a circle: drop the edges from a submodule back up to its own packages
    for n in graph:
        graph[n] = {i for i in graph[n] if not n.startswith(i + ".")}
    circles, state = [], {}

    def visit(n, stack):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == "open":
                circles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m, stack)
        stack.pop()
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [])
    assert not circles, [" -> ".join(c) for c in circles]
