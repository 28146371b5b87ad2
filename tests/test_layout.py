"""The add-on's layout, held by its imports (read with ``ast``; nothing is imported or run).

The core (``cape_addon/core/``) never imports Blender or the Blender layer. In the Blender layer
(``cape_addon/blender/``) every module lives in one of four subpackages, and each subpackage
imports only itself and those before it in :data:`LAYERS`: ``io`` (Blender data in and out, the
data path's stages) the core alone, ``preview`` also ``io``, ``bake`` also ``preview`` (a bake
stops the preview), ``ui`` any of them; ``blender/__init__.py`` registers what ``ui`` and
``preview`` define. A subpackage's ``__init__.py`` is its docstring alone (no facade handing names
on), and only ``ui`` defines Blender's UI classes (operators, panels, properties, preferences).
"""
from __future__ import annotations

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ADDON = os.path.join(ROOT, "cape_addon")
LAYER = "cape_addon.blender"
#: the Blender layer's subpackages, in order: each imports only itself and those before it
LAYERS = ("io", "preview", "bake", "ui")
#: modules that exist only inside Blender
BLENDER = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "gpu_extras", "aud", "blf", "bl_math", "bl_ui",
           "idprop", "imbuf", "freestyle", "addon_utils", "bl_operators"}
#: the bpy.types bases of the classes Blender registers for its interface
UI_BASES = {"Operator", "Panel", "Menu", "UIList", "Header", "PropertyGroup", "AddonPreferences", "Gizmo", "GizmoGroup"}


def modules(under: str = "") -> dict[str, str]:
    """{dotted module name: file} of every module of the add-on below ``cape_addon/<under>``."""
    out = {}
    for folder, dirs, files in os.walk(os.path.join(ADDON, under)):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for f in sorted(files):
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].replace(os.sep, ".")
                out[rel.removesuffix(".__init__")] = os.path.join(folder, f)
    return out


ALL = modules()


def imports(name: str) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in module ``name``, at the top or in a function, with
    relative imports resolved; ``from P import m`` names the module ``P.m`` where ``m`` is one."""
    path = ALL[name]
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(open(path, encoding="utf-8").read(), path)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            out += [(node.lineno, f"{base}.{a.name}" if f"{base}.{a.name}" in ALL else base) for a in node.names]
    return out


def where(name: str, line: int) -> str:
    return f"{os.path.relpath(ALL[name], ROOT)}:{line}"


def layer_of(name: str) -> str | None:
    """The subpackage of the Blender layer that module ``name`` lies in (None: the layer's own
    __init__.py, or a module outside the layer)."""
    parts = name.split(".")
    return parts[2] if name.startswith(LAYER + ".") else None


def test_the_core_never_imports_blender_or_the_blender_layer():
    bad = [f"{where(m, line)} imports {target}" for m in modules("core") for line, target in imports(m)
           if target.split(".")[0] in BLENDER or target == LAYER or target.startswith(LAYER + ".")]
    assert not bad, "the core is plain Python (numpy, onnxruntime): " + "; ".join(bad)


def test_every_module_of_the_blender_layer_lies_in_one_of_its_subpackages():
    stray = [os.path.relpath(ALL[m], ROOT) for m in modules("blender")
             if m != LAYER and (layer_of(m) not in LAYERS or m.count(".") > 3)]
    assert not stray, f"place these in one of blender/{{{', '.join(LAYERS)}}}/: {stray}"


def test_each_subpackage_imports_only_itself_and_those_before_it():
    bad = []
    for m in modules("blender"):
        if layer_of(m) not in LAYERS:
            continue  # the layer's __init__.py, or a stray module (the test above)
        allowed = LAYERS[:LAYERS.index(layer_of(m)) + 1]
        for line, target in imports(m):
            if target == "cape_addon" or target == LAYER:
                bad.append(f"{where(m, line)} imports {target} (the registration, not a module of the layer)")
            elif target.startswith(LAYER + ".") and layer_of(target) not in allowed:
                bad.append(f"{where(m, line)} imports {target}: blender/{layer_of(m)}/ may import only "
                           f"{', '.join(f'{p}/' for p in allowed)}")
    assert not bad, "; ".join(bad)


def test_a_subpackage_init_is_its_docstring_alone():
    faces = [os.path.relpath(ALL[f"{LAYER}.{p}"], ROOT) for p in LAYERS
             if [type(n) for n in ast.parse(open(ALL[f"{LAYER}.{p}"], encoding="utf-8").read()).body] != [ast.Expr]]
    assert not faces, f"import the modules themselves; these hand names on or hold code: {faces}"


def test_only_ui_defines_blenders_ui_classes():
    bad = []
    for m in modules("blender"):
        if layer_of(m) == "ui":
            continue
        for node in ast.walk(ast.parse(open(ALL[m], encoding="utf-8").read())):
            if isinstance(node, ast.ClassDef):
                bases = {b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", "") for b in node.bases}
                if bases & UI_BASES:
                    bad.append(f"{where(m, node.lineno)} class {node.name}")
    assert not bad, f"Blender's UI classes belong in blender/ui/: {bad}"
