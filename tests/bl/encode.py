"""Encode: a clothed mesh decoded from a known code (seed 7, the rest pose) is encoded back on a
body wearing another code (seed 3): z moves to a code that reproduces that surface (far closer
than seed 3's, close to seed 7's own decoding), the strength stays near 1, and the preview shows
it. encode.py BUNDLE"""
import sys

import bpy
import numpy as np

import _bl

_bl.enable()
_bl.clean_scene()
assert bpy.ops.cape.add_body(bundle_path=sys.argv[-1]) == {"FINISHED"}
obj = next(o for o in bpy.context.scene.objects if o.type == "MESH")
_bl.activate(obj)
obj.cape.outfit = "longlong"
obj.cape.seed = 7
assert bpy.ops.cape.dress() == {"FINISHED"}
kbs = obj.data.shape_keys.key_blocks
clothed = _bl.coords(kbs["CAPE_preview"])
rest = _bl.coords(kbs["Basis"])
z7 = np.array([v.value for v in obj.cape.z], np.float32)
tris = np.array([p.vertices[:] for p in obj.data.polygons])
me = bpy.data.meshes.new("Clothed")
me.from_pydata(clothed.tolist(), [], tris.tolist())
src = bpy.data.objects.new("Clothed", me)
bpy.context.scene.collection.objects.link(src)
_bl.activate(obj)
obj.cape.seed = 3
other = _bl.coords(kbs["CAPE_preview"])
z3 = np.array([v.value for v in obj.cape.z], np.float32)
assert bpy.ops.cape.encode(source="Clothed") == {"FINISHED"}
z = np.array([v.value for v in obj.cape.z], np.float32)
got = _bl.coords(kbs["CAPE_preview"])
cloth = np.linalg.norm(clothed - rest, axis=1) > 2e-3
d = lambda a: float(np.linalg.norm(a - clothed, axis=1)[cloth].mean() * 1000)  # noqa: E731
print(f"encode: seed 3 {d(other):.2f} mm, encoded {d(got):.2f} mm, |z| {np.linalg.norm(z):.2f}, "
      f"|z - z7| {np.linalg.norm(z - z7):.2f}, |z - z3| {np.linalg.norm(z - z3):.2f}, strength {obj.cape.strength:.3f}")
assert 0.8 < obj.cape.strength < 1.25, obj.cape.strength
assert np.linalg.norm(z - z7) < np.linalg.norm(z - z3) and np.linalg.norm(z) > 0.3 * np.linalg.norm(z7)
assert d(got) < 0.35 * d(other), (d(got), d(other))
print("ENCODE OK")
