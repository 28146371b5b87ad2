"""Adding a body: the bundle's body as an armature and a skinned mesh, and the demo scene."""
from __future__ import annotations

import bpy
import numpy as np

from ...core.body import bone_tail
from ...core.bonemap import required_joints
from ...core.runtime import bundle_to_zup, sample_z
from . import state
from .dresser import set_bone_map, set_z

def add_body(context, bundle):
    """Create the bundle's body: an armature (one bone per joint, rest = the body's T-pose) and
    the skinned mesh parented to it with an Armature modifier. Returns (mesh_obj, arm_obj)."""
    obj, arm = create_rigged_body(context, bundle.body, list(bundle.body.joint_names), "CAPE Body",
                                  bundle_to_zup(bundle))
    joints = required_joints(bundle.condition_joints)
    set_bone_map(obj.cape, {j: j for j in joints}, joints)
    set_z(obj, sample_z(obj.cape.seed, bundle.latent_size))
    return obj, arm


def demo_scene(context, n_frames: int, bundle_path: str = "", fps: int = 24):
    """The demo: a scene holding only the bundle's body (Add Body) with the built-in motion keyed
    over frames 1..n_frames at ``fps``. Returns (mesh object, armature object, bundle)."""
    from . import animate

    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scn = context.scene
    scn.render.fps = fps
    path, where = (bundle_path, "given") if bundle_path else state.bundle_source(None)
    bundle = state.get_bundle(path, networks=False, where=where)
    obj, arm = add_body(context, bundle)
    if bundle_path:
        obj.cape.bundle_path = bundle_path
    animate.key_demo_motion(obj, arm, bundle, n_frames, fps=fps)
    scn.frame_start, scn.frame_end = 1, n_frames
    scn.frame_set(1)
    return obj, arm, bundle


def skinned_mesh(collection, name: str, V, F, arm, weights, bone_names, min_weight: float = 1e-6, smooth: bool = True):
    """A mesh object (V (n, 3), F (m, 3)) linked to ``collection``, parented to ``arm``, with one
    vertex group per bone (weights (n, len(bone_names)) above ``min_weight``) and an Armature
    modifier."""
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(V).tolist(), [], np.asarray(F).tolist())
    if smooth:
        me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), bool))
    me.update()
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    obj.parent = arm
    for j, bname in enumerate(bone_names):
        vg = obj.vertex_groups.new(name=bname)
        for i in np.flatnonzero(weights[:, j] > min_weight):
            vg.add([int(i)], float(weights[i, j]), "REPLACE")
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mod.use_vertex_groups = True
    return obj


def create_rigged_body(context, body, bone_names: list[str], name: str, to_blender=None):
    """A skinned body as Blender objects: an armature with one bone per joint (named
    ``bone_names``, T-pose rest from the body's joints) and the mesh, parented to it, with one
    vertex group per bone and an Armature modifier; at the 3D cursor, in scene units.

    Args:
        body: a :class:`cape_addon.core.body.Body`.
        to_blender: (3, 3) rotation from the body's frame to Blender's (default identity).
    Returns:
        (mesh object, armature object).
    """
    unit = context.scene.unit_settings.scale_length or 1.0
    C = (np.eye(3) if to_blender is None else np.asarray(to_blender)) / unit  # body metres → scene units
    V = body.vertices @ C.T
    J = body.joints @ C.T
    coll = context.collection or context.scene.collection
    arm_data = bpy.data.armatures.new(f"{name} Armature")
    arm = bpy.data.objects.new(f"{name} Armature", arm_data)
    arm.location = context.scene.cursor.location
    coll.objects.link(arm)
    view_layer = context.view_layer
    for o in view_layer.objects:
        if o is not None:  # a view layer can list objects removed this update as None
            o.select_set(False)
    view_layer.objects.active = arm
    arm.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = []
    for j, bname in enumerate(bone_names):
        eb = arm_data.edit_bones.new(bname)
        eb.head = J[j]
        eb.tail = bone_tail(j, J, body.parents)
        ebs.append(eb)
    for j, p in enumerate(body.parents):
        if p >= 0:
            ebs[j].parent = ebs[p]
    bpy.ops.object.mode_set(mode="OBJECT")
    obj = skinned_mesh(coll, name, V, body.faces, arm, body.weights, bone_names)
    arm.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    return obj, arm
