"""A character made of quads (as MPFB, MakeHuman and most hand-modelled bodies are) is fitted
and dressed as it is: its faces stay quads, nothing asks to triangulate it."""
import bpy
import bmesh  # noqa: E402  (comes with bpy)
import numpy as np

import _bl

_bl.enable()
_bl.clean_scene()
obj, arm = _bl.add_body_with_motion(6)
me = obj.data
bm = bmesh.new()
bm.from_mesh(me)
bmesh.ops.join_triangles(bm, faces=bm.faces, angle_face_threshold=3.14, angle_shape_threshold=3.14)
bm.to_mesh(me)
bm.free()
me.update()
sizes = np.array([len(p.vertices) for p in me.polygons])
assert (sizes == 4).mean() > 0.9, np.bincount(sizes)
faces_before = [tuple(p.vertices) for p in me.polygons]
_bl.activate(obj)
assert bpy.ops.cape.fit() == {"FINISHED"}
assert bpy.ops.cape.bake(frame_start=1, frame_end=6) == {"FINISHED"}
assert [tuple(p.vertices) for p in me.polygons] == faces_before  # the faces are left alone
d = _bl.offsets(obj, "CAPE_bake_3")
moved = np.linalg.norm(d, axis=1) > 1e-3
assert 0.1 < moved.mean() < 0.8, moved.mean()
print("QUADS OK")
