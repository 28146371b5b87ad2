"""Every panel draws, for an undressed, a dressed (baked) and a fitted object, against a stand-in
layout that records each call and checks it: every property a panel shows exists on its data,
every operator it offers is registered, every icon is one of Blender's. A typo in a property name
fails here. The Model panel shows the bundle's licence, and warns for a bundle that is not
redistributable (a copy of the shipped bundle, marked so)."""
import json
import os
import shutil
import tempfile

import bpy
import numpy as np

import _bl

_bl.enable()
panels = _bl.addon("blender.ui.panels")
state = _bl.addon("blender.io.state")
ICONS = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())


class Layout:
    """Records layout calls; checks props and operators."""

    def __init__(self, log):
        self.log = log

    def _sub(self, *a, **k):
        return Layout(self.log)

    row = column = box = split = grid_flow = column_flow = _sub

    def prop(self, data, name, icon="NONE", **k):
        assert icon in ICONS, f"no icon {icon!r} (property {name})"
        assert name in data.bl_rna.properties, f"no property {name!r} on {data!r}"
        self.log.append(("prop", name))

    def prop_search(self, data, name, search_data, search_name, **k):
        assert name in data.bl_rna.properties, f"no property {name!r} on {data!r}"
        assert hasattr(search_data, search_name), f"no collection {search_name!r} on {search_data!r}"
        self.log.append(("prop_search", name))

    def operator(self, idname, icon="NONE", **k):
        assert icon in ICONS, f"no icon {icon!r} (operator {idname})"
        mod, name = idname.split(".")
        cls = getattr(bpy.types, f"{mod.upper()}_OT_{name}", None)
        assert cls is not None, f"operator {idname} is not registered"
        self.log.append(("operator", idname))
        return type("Props", (), {})()

    def label(self, text="", icon="NONE", **k):
        assert icon in ICONS, f"no icon {icon!r} (label {text!r})"
        self.log.append(("label", text))

    def separator(self, **k):
        pass

    def __setattr__(self, name, value):  # enabled, alert, active, scale_y ...
        object.__setattr__(self, name, value)


def draw_all(obj, what):
    _bl.activate(obj)
    drawn = {}
    for cls in panels.classes:
        if hasattr(cls, "poll") and not cls.poll(bpy.context):
            continue
        log = []
        cls.draw(type("Panel", (), {"layout": Layout(log), "bl_label": cls.bl_label})(), bpy.context)
        drawn[cls.__name__] = log
    assert "CAPE_PT_main" in drawn and len(drawn) >= 5, (what, sorted(drawn))
    return drawn


def licence_lines(drawn, licence):
    """The Model panel's labels that show ``licence`` (wrapped over lines, the first one starting
    "Licence: "), and whether the panel warns that the bundle is not redistributable."""
    labels = [t for k, t in drawn["CAPE_PT_model"] if k == "label"]
    want = " ".join(f"Licence: {licence}".split())
    start = next((i for i, t in enumerate(labels) if t.startswith("Licence: ")), None)
    assert start is not None, f"no licence line in the Model panel: {labels}"
    for end in range(start + 1, len(labels) + 1):
        if " ".join(" ".join(labels[start:end]).split()) == want:
            return labels[start:end], any(t.startswith("Not redistributable") for t in labels)
    raise AssertionError(f"the Model panel does not show the licence {licence!r}: {labels[start:]}")


_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(6)
undressed = draw_all(obj, "undressed")
assert ("operator", "cape.dress") in sum(undressed.values(), [])
# the shipped bundle: its licence, no warning
shipped = state.bundle_for(obj, networks=False)
assert shipped.redistributable and shipped.licence == "Apache-2.0", (shipped.redistributable, shipped.licence)
lines, warns = licence_lines(undressed, shipped.licence)
assert not warns, lines
# a bundle that is not redistributable: its licence, in full, and the warning
tmp = tempfile.mkdtemp(prefix="cape_panels_")
restricted = os.path.join(tmp, "restricted")
shutil.copytree(shipped.path, restricted)
m = json.load(open(os.path.join(restricted, "bundle.json")))
m.update(redistributable=False, licence="Non-commercial research only; not redistributable. A test licence that is "
         "long enough to need several lines in the sidebar, ending here.")
json.dump(m, open(os.path.join(restricted, "bundle.json"), "w"))
obj.cape.bundle_path = restricted
lines, warns = licence_lines(draw_all(obj, "restricted bundle"), m["licence"])
assert warns, lines
assert len(lines) > 1 and all(len(line) <= 48 for line in lines), lines  # wrapped to the sidebar's width
obj.cape.bundle_path = ""
shutil.rmtree(tmp)
assert bpy.ops.cape.bake(frame_start=1, frame_end=6) == {"FINISHED"}
assert bpy.ops.cape.dress() == {"FINISHED"}
dressed = draw_all(obj, "dressed")
labels = [t for k, t in sum(dressed.values(), []) if k == "label"]
assert any("Baked frames 1–6" in t for t in labels), labels
# a fitted object of another topology (the body, remeshed by dropping the triangle order)
me = obj.data.copy()
fitted = obj.copy()
fitted.data = me
bpy.context.scene.collection.objects.link(fitted)
faces = np.array([p.vertices[:] for p in me.polygons])[::-1]
me2 = bpy.data.meshes.new("other")
co = np.array([v.co[:] for v in obj.data.vertices])
me2.from_pydata(co.tolist(), [], faces.tolist())
fitted.data = me2
fitted.shape_key_clear() if fitted.data.shape_keys else None
_bl.activate(fitted)
assert bpy.ops.cape.fit() == {"FINISHED"}
fitted_draw = draw_all(fitted, "fitted")
assert ("operator", "cape.fit") in sum(fitted_draw.values(), [])
fit_lines = " ".join(t for k, t in sum(fitted_draw.values(), []) if k == "label")
assert "Registered by shape space + smooth ICP; left: torso" in fit_lines, fit_lines
# undo: every operator that changes the scene takes part in it; those that only write files
# (exports) say in their description that they cannot be undone
ops = _bl.addon("blender.ui.operators")
for cls in ops.classes:
    if cls.bl_idname in ("cape.export_alembic", "cape.export_usd"):
        assert "UNDO" not in cls.bl_options and "not undoable" in cls.__doc__, cls.bl_idname
    else:
        assert {"REGISTER", "UNDO"} <= set(cls.bl_options), cls.bl_idname
print("PANELS OK")
