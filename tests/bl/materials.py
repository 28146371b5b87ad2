"""Garments as materials: Dress splits the mesh into skin, top and bottom (vertex groups
weighted by coverage, material slots, faces assigned) from the decoded clothing; the user's own
material stays on the skin; another outfit dressed updates the split; Clear restores all."""
import bpy
import numpy as np

import _bl

_bl.enable()
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(12)
me = obj.data
own = bpy.data.materials.new("MySkin")
me.materials.append(own)
before = _bl.snapshot(obj)
_bl.activate(obj)
obj.cape.outfit = "longlong"
assert bpy.ops.cape.dress() == {"FINISHED"}
names = [m.name for m in me.materials]
assert names == ["MySkin", "CAPE_top", "CAPE_bottom"], names  # the user's slot first, untouched
idx = np.zeros(len(me.polygons), np.int32)
me.polygons.foreach_get("material_index", idx)
counts = np.bincount(idx, minlength=3)
assert (counts > 500).all(), counts  # skin, top and bottom faces


def group(name):
    w = np.zeros(len(me.vertices))
    gi = obj.vertex_groups[name].index
    for v in me.vertices:
        for g in v.groups:
            if g.group == gi:
                w[v.index] = g.weight
    return w


top, bottom = group("CAPE_top"), group("CAPE_bottom")
z = np.array([v.co.z for v in me.vertices])
assert np.allclose(top + bottom, np.clip(top + bottom, 0, 1)) and (top > 0.5).sum() > 1000
shin = (z > 0.2) & (z < 0.4)
assert bottom[shin].mean() > 0.5 > top[shin].mean()  # long trousers: the shins wear the bottom
face_z = np.array([np.mean([me.vertices[i].co.z for i in p.vertices]) for p in me.polygons])
assert (idx[(face_z > 0.2) & (face_z < 0.4)] == 2).mean() > 0.5
# another outfit, dressed again: the split follows (short legs: bare shins)
obj.cape.outfit = "shortshort"
assert bpy.ops.cape.dress() == {"FINISHED"}
assert [m.name for m in me.materials] == ["MySkin", "CAPE_top", "CAPE_bottom"]
assert group("CAPE_bottom")[shin].mean() < 0.2
me.polygons.foreach_get("material_index", idx)
assert (idx[(face_z > 0.2) & (face_z < 0.4)] == 0).mean() > 0.5  # the user's own material there again
assert bpy.ops.cape.clear() == {"FINISHED"}
obj.cape.outfit = "shortlong"  # the setting the test changed (Clear keeps settings)
_bl.assert_same(before, _bl.snapshot(obj), "clear after materials")

# the user's own material dropped into the CAPE_top slot, and a material of theirs given to the
# feet after the dressing: dressing again keeps both (the garment faces follow the new outfit)
obj.cape.outfit = "shortshort"
assert bpy.ops.cape.dress() == {"FINISHED"}
me.materials[1] = denim = bpy.data.materials.new("Denim")
me.materials.append(bpy.data.materials.new("Shoes"))
me.polygons.foreach_get("material_index", idx)
feet = (face_z < 0.04) & (idx == 0)
assert feet.sum() > 50, feet.sum()
idx[feet] = 3
me.polygons.foreach_set("material_index", idx)
obj.cape.outfit = "longlong"
assert bpy.ops.cape.dress() == {"FINISHED"}
assert [m.name for m in me.materials] == ["MySkin", "Denim", "CAPE_bottom", "Shoes"], [m.name for m in me.materials]
me.polygons.foreach_get("material_index", idx)
assert (idx[feet] == 3).all(), np.bincount(idx[feet])  # the feet keep the user's material
assert (idx[(face_z > 0.2) & (face_z < 0.4)] == 2).mean() > 0.5 and (idx == 1).sum() > 500  # trousers; the top in Denim
# Clear takes the slots it added out, Denim's too, and leaves the user's own where they point
assert bpy.ops.cape.clear() == {"FINISHED"}
assert [m.name for m in me.materials] == ["MySkin", "Shoes"], [m.name for m in me.materials]
me.polygons.foreach_get("material_index", idx)
assert (idx[feet] == 1).all() and (idx[~feet] == 0).all()
assert denim.name in bpy.data.materials  # the user's material itself stays
print("MATERIALS OK")
