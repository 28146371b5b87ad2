"""What scripts/bake_anim.py writes, read back: the Alembic's dressed mesh against the bare posed
body (--strength 0.5 halves the clothing, --allow-inside adds only inward motion), and a pose
file at 120 fps played into a 30 fps scene (joint rotations and root translation)."""
import os
import sys

import bpy
import numpy as np

import _bl

tmp = sys.argv[-1]
_bl.enable()
geometry = _bl.addon("core.geometry")
rot = _bl.addon("core.rotations")


def imported(abc):
    existing = set(bpy.data.objects)
    bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
    (ob,) = [o for o in bpy.data.objects if o not in existing and o.type == "MESH"]
    return ob


bpy.ops.wm.open_mainfile(filepath=os.path.join(tmp, "full.blend"))
body = bpy.data.objects["CAPE Body"]
scn = bpy.context.scene
frames = (2, 7, 11)
bare = {}
for f in frames:
    scn.frame_set(f)
    bare[f] = _bl.evaluated_world_bare(body)
faces = np.array([p.vertices[:] for p in body.data.polygons])
disp = {}
for name in ("full", "half", "inside"):
    ob = imported(os.path.join(tmp, f"{name}.abc"))
    for f in frames:
        scn.frame_set(f)
        disp[name, f] = _bl.evaluated_world(ob) - bare[f]
for f in frames:
    full, half, inside = disp["full", f], disp["half", f], disp["inside", f]
    mag = np.linalg.norm(full, axis=1)
    cloth = mag > 2e-3
    assert cloth.mean() > 0.15 and mag.max() < 0.15, (f, cloth.mean(), mag.max())  # clothing, not noise, not the bare body
    ratio = np.linalg.norm(half, axis=1)[cloth] / mag[cloth]
    assert abs(np.median(ratio) - 0.5) < 0.02 and (np.abs(ratio - 0.5) < 0.1).mean() > 0.9, (f, np.median(ratio))
    # --allow-inside keeps what Keep Outside removes: the difference points into the body only
    n = geometry.vertex_normals(bare[f], faces)
    diff = inside - full
    moved = np.linalg.norm(diff, axis=1) > 1e-4
    inward = np.einsum("ij,ij->i", diff, n)
    cos = inward / np.maximum(np.linalg.norm(diff, axis=1), 1e-12)
    # (against the normals of the posed bare mesh: Keep Outside removes the inward part along the
    # rest normal, which the skinning carries along; in a closed armpit that direction lies nearly
    # in the posed surface's tangent plane: with v3.5, which lays the cloth into the creases, 3 of
    # 25 vertices there at cos 0.03-0.15. Never clearly outward, and inward nearly everywhere)
    assert moved.any() and (inward[moved] < 0).mean() >= 0.8 and (cos[moved] < 0.5).all(), (
        f, moved.sum(), (inward[moved] < 0).mean(), cos[moved].max())

# the pose file: 120 fps into the 30 fps scene, every 4th file frame, translation from the first
d = np.load(os.path.join(tmp, "motion120.npz"))
bpy.ops.wm.open_mainfile(filepath=os.path.join(tmp, "posed.blend"))
scn = bpy.context.scene
assert scn.render.fps == 30
arm = bpy.data.objects["CAPE Body Armature"]
state = _bl.addon("blender.io.state")
bundle = state.bundle_for(bpy.data.objects["CAPE Body"], networks=False)
C = bundle.body.smpl_to_body
for k in (0, 3, 9):
    scn.frame_set(1 + k)
    dg = bpy.context.evaluated_depsgraph_get()
    pb = arm.evaluated_get(dg).pose.bones
    want = rot.change_of_frame(rot.axis_angle_to_matrix(d["poses"][4 * k, :72].reshape(24, 3)), C)  # local, body frame
    for j in ("L_Hip", "L_Knee", "Spine1", "L_Elbow"):
        name = j
        parent = pb[name].parent
        G = np.array(pb[name].matrix)[:3, :3] @ np.array(arm.data.bones[name].matrix_local)[:3, :3].T
        Gp = np.array(parent.matrix)[:3, :3] @ np.array(arm.data.bones[parent.name].matrix_local)[:3, :3].T
        local = Gp.T @ G
        J = list(bundle.body.joint_names).index(j)
        np.testing.assert_allclose(local, want[J], atol=2e-4, err_msg=f"{j} at scene frame {1 + k}")
    root = np.array(pb["Pelvis"].head) - np.array(arm.data.bones["Pelvis"].head_local)
    np.testing.assert_allclose(root, (d["trans"][4 * k] - d["trans"][0]) @ C.T, atol=1e-4)
print("BAKE OUTPUTS OK")
