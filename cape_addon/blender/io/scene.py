"""Reading Blender data as numpy arrays: the armature of a mesh, its pose, rest and evaluated
coordinates, skin weights, triangles (the extension's own shape keys: :mod:`.shapekeys`)."""
from __future__ import annotations

import numpy as np

from ...core.dressing import DressError
from . import compat

def armature_of(obj):
    """The armature object of the mesh's first Armature modifier, or raise DressError."""
    if obj is None or obj.type != "MESH":
        raise DressError("select a mesh object (the body to dress)")
    for mod in obj.modifiers:
        if mod.type == "ARMATURE":
            if mod.object is None or mod.object.type != "ARMATURE":
                raise DressError(f"the Armature modifier '{mod.name}' of {obj.name} has no armature object")
            return mod.object
    raise DressError(f"{obj.name} has no Armature modifier: rig it to an armature first (or use Add Body)")


def listed(names: list[str], most: int = 3) -> str:
    """``a, b, c and 4 more``: the first ``most`` names of a list for a message."""
    more = f" and {len(names) - most} more" if len(names) > most else ""
    return ", ".join(names[:most]) + more


def check_own_mesh(obj) -> None:
    """Raise DressError where ``obj``'s mesh data is shared with other objects (a linked
    duplicate, Alt+D): the shape keys, the fit and the materials live on the mesh, so dressing
    one object would silently change the others."""
    import bpy

    me = obj.data
    if me.users - int(me.use_fake_user) <= 1:
        return
    others = sorted(o.name for o in bpy.data.objects if o.data == me and o != obj)
    if others:
        raise DressError(f"{obj.name}'s mesh '{me.name}' is shared with {listed(others)} (a linked "
                         "duplicate): CAPE would change them too. Make it single-user first (Object ▸ Relations ▸ "
                         "Make Single User ▸ Object & Data)")


def triangles(mesh) -> np.ndarray | None:
    """(F, 3) int64 triangle list in polygon order, or None if some face is not a triangle."""
    n = len(mesh.polygons)
    sizes = np.empty(n, np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    if n == 0 or (sizes != 3).any():
        return None
    loops = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    return loops.reshape(-1, 3).astype(np.int64)


def surface_triangles(mesh) -> np.ndarray:
    """(T, 3) int64 triangles of any polygon mesh: its faces where all are triangles, else
    Blender's own triangulation of its polygons (loop triangles); the mesh is not changed."""
    tri = triangles(mesh)
    if tri is not None:
        return tri
    mesh.calc_loop_triangles()
    t = np.empty(len(mesh.loop_triangles) * 3, np.int32)
    mesh.loop_triangles.foreach_get("vertices", t)
    return t.reshape(-1, 3).astype(np.int64)


def vertex_coords(mesh) -> np.ndarray:
    """(V, 3) float32 vertex positions of a mesh."""
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    coll, field = compat.positions(mesh)
    coll.foreach_get(field, co)
    return co.reshape(-1, 3)


def key_coords(kb) -> np.ndarray:
    """(V, 3) float32 coordinates of a shape key."""
    pts = compat.key_points(kb)
    co = np.empty(len(pts) * 3, np.float32)
    pts.foreach_get("co", co)
    return co.reshape(-1, 3)


def rest_coords(obj) -> np.ndarray:
    """(V, 3) float32 rest coordinates: the reference (Basis) shape key, else the vertices."""
    keys = obj.data.shape_keys
    if keys is not None and len(keys.key_blocks):
        return key_coords(keys.reference_key)
    return vertex_coords(obj.data)


def evaluated_world(obj, depsgraph=None) -> np.ndarray:
    """(V, 3) float64 world coordinates of the evaluated mesh (shape keys, modifiers)."""
    import bpy

    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        co = vertex_coords(me)
        M = np.array(ev.matrix_world)
    finally:
        ev.to_mesh_clear()
    return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def bone_rest(arm) -> dict[str, np.ndarray]:
    return {b.name: np.array(b.matrix_local, dtype=np.float64) for b in arm.data.bones}


def vertex_group_weights(obj, names: list[str]) -> np.ndarray:
    """(V, len(names)) weights of the mesh's vertex groups of those names (0 where a vertex or
    name has none)."""
    W = np.zeros((len(obj.data.vertices), len(names)))
    groups = {g.name: g.index for g in obj.vertex_groups}
    col = {groups[n]: k for k, n in enumerate(names) if n in groups}
    for v in obj.data.vertices:
        for g in v.groups:
            k = col.get(g.group)
            if k is not None:
                W[v.index, k] = g.weight
    return W


def armature_modifier(obj):
    return next((m for m in obj.modifiers if m.type == "ARMATURE"), None)


def skin_weights(obj, arm) -> tuple[list[str], np.ndarray] | None:
    """(deforming bone names, (V, nb) weights) of the mesh's Armature modifier, or None where the
    modifier deforms otherwise than plain vertex-group linear blending (envelopes, preserve volume,
    a multi-modifier, no vertex groups) or no vertex is weighted."""
    mod = armature_modifier(obj)
    if (mod is None or not mod.use_vertex_groups or mod.use_bone_envelopes or mod.use_deform_preserve_volume
            or mod.use_multi_modifier or mod.vertex_group):
        return None
    groups = {g.name for g in obj.vertex_groups}
    names = [b.name for b in arm.data.bones if b.use_deform and b.name in groups]
    if not names:
        return None
    W = vertex_group_weights(obj, names)
    return (names, W) if W.any() else None


def posed_bones(arm_eval, names: list[str]) -> np.ndarray:
    """(J, 4, 4) armature-space pose matrices of the named bones (evaluated armature), read in
    one call for all bones."""
    bones = arm_eval.pose.bones
    flat = np.empty(len(bones) * 16, np.float32)
    bones.foreach_get("matrix", flat)
    index = {b.name: i for i, b in enumerate(bones)} if len(names) > 8 else None
    rows = [index[n] for n in names] if index is not None else [bones.find(n) for n in names]
    # foreach_get gives each matrix column-major (Blender's memory order): transpose to rows
    return flat.reshape(-1, 4, 4)[rows].transpose(0, 2, 1).astype(np.float64)


def arm_to_mesh(obj, arm) -> np.ndarray:
    return np.array(obj.matrix_world.inverted_safe() @ arm.matrix_world, dtype=np.float64)
