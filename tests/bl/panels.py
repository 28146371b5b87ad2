"""Every panel draws, for an undressed, a dressed (baked) and a fitted object, against a stand-in
layout that records each call and checks it: every property a panel shows exists on its data,
every operator it offers is registered. A typo in a property name fails here."""
import bpy
import numpy as np

import _bl

_bl.enable()
panels = _bl.addon("blender.panels")


class Layout:
    """Records layout calls; checks props and operators."""

    def __init__(self, log):
        self.log = log

    def _sub(self, *a, **k):
        return Layout(self.log)

    row = column = box = split = grid_flow = column_flow = _sub

    def prop(self, data, name, **k):
        assert name in data.bl_rna.properties, f"no property {name!r} on {data!r}"
        self.log.append(("prop", name))

    def prop_search(self, data, name, search_data, search_name, **k):
        assert name in data.bl_rna.properties, f"no property {name!r} on {data!r}"
        assert hasattr(search_data, search_name), f"no collection {search_name!r} on {search_data!r}"
        self.log.append(("prop_search", name))

    def operator(self, idname, **k):
        mod, name = idname.split(".")
        cls = getattr(bpy.types, f"{mod.upper()}_OT_{name}", None)
        assert cls is not None, f"operator {idname} is not registered"
        self.log.append(("operator", idname))
        return type("Props", (), {})()

    def label(self, text="", **k):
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


_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(6)
undressed = draw_all(obj, "undressed")
assert ("operator", "cape.dress") in sum(undressed.values(), [])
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
print("PANELS OK")
