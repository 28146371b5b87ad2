"""Blender's cloth solver on one tiny planned sequence (bpy module, no extension needed):

1. pinned cloth vertices follow Blender's Armature modifier exactly where the project's own
   skinning (core.body.skin) puts them, so the simulation and the mapping share one body;
2. the mapping's clothed points lie on the simulated cloth (where a ray met it) and unpose
   exactly: LBS(rest + displacement) is the clothed point;
3. a synthetic "cloth" 1 cm out along the posed normals maps to 1 cm displacements.
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402,F401  (mathutils comes with bpy)
import numpy as np  # noqa: E402
from mathutils.bvhtree import BVHTree  # noqa: E402

from cape_addon.core.body import Body, forward_kinematics, skin  # noqa: E402
from capenet.data import simulated as S  # noqa: E402

body = Body.load(os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
sim = S.Simulator(body)
p = S.plan(0, {"train": (2, 6), "val": (0, 6), "test": (0, 6)})[1]
top, bottom = sim.base.garments(p.style())
frames = {}
sim.run(p, log=lambda s: None, on_frame=lambda f, pose, cloth: frames.__setitem__(f, (pose, cloth)))
assert len(frames) == S.SETTLE + S.TRANSITION + 6

# 1. pinned vertices: Blender's armature == core skinning
worst = 0.0
for f, (pose, cloth) in frames.items():
    T = forward_kinematics(body.joints, body.parents, body.smpl_pose_to_rotmats(pose[None]))
    for g, (P, _, _) in zip((top, bottom), cloth):
        pinned = g.pin > 0.999
        ref = skin(g.vertices[None], g.weights, T)[0]
        worst = max(worst, float(np.abs(P[pinned] - ref[pinned]).max()))
assert worst < 2e-4, f"pinned cloth is {worst * 1000:.3f} mm off the skinned position"

# 2. mapped points lie on the cloth and unpose exactly
f = max(frames)
pose, cloth = frames[f]
rot = body.smpl_pose_to_rotmats(pose[None])[0]
cu, cl = sim.base.coverage(p.style())
reach = sim.mapper.reach([top, bottom])
Vp, Np, A = sim.mapper.posed_body(rot)
h = np.full(body.n_vertices, np.nan)
h[sim.mapper.cand] = sim.mapper.cast(Vp, Np, cloth, reach)
disp, counts = sim.mapper.map_frame(rot, cloth, reach, np.maximum(cu, cl) > 0.9)
assert counts["hits"] > 2000, counts
T = forward_kinematics(body.joints, body.parents, rot[None])
clothed = skin(body.vertices[None] + disp[None], body.weights, T)[0]
hit = np.flatnonzero(np.isfinite(h) & (h > S.CLEARANCE))
trees = [BVHTree.FromPolygons(P.tolist(), F.tolist(), all_triangles=True) for P, F, _ in cloth]
dist = np.array([min(t.find_nearest(clothed[v].tolist())[3] for t in trees) for v in hit])
assert np.percentile(dist, 99) < 5e-4 and dist.max() < 2e-3, (np.percentile(dist, 99), dist.max())
np.testing.assert_allclose(clothed[hit], Vp[hit] + h[hit, None] * Np[hit], atol=1e-6)
bare = np.linalg.norm(disp, axis=-1) == 0
assert bare[np.setdiff1d(np.arange(body.n_vertices), sim.mapper.cand)].all()  # head, hands, feet stay bare

# 3. a synthetic cloth 1 cm out of the posed skin maps to 1 cm
shell = Vp + 0.01 * Np
parts = np.argmax(sim.base.part_weights[body.faces].sum(1), 1)
every = [np.ones(len(sim.mapper.cand), bool)]
disp, counts = sim.mapper.map_frame(rot, [(shell, body.faces, parts)], every, np.zeros(body.n_vertices, bool))
mag = np.linalg.norm(disp[sim.mapper.cand], axis=-1)
assert counts["hits"] > 0.97 * len(sim.mapper.cand), counts
moved = mag > 0
clothed = skin(body.vertices[None] + disp[None], body.weights, T)[0]
off = np.linalg.norm(clothed[sim.mapper.cand[moved]] - shell[sim.mapper.cand[moved]], axis=1)
# exact except where the offset surface folds over itself (armpits, crotch, between the legs)
assert (off < 2e-4).mean() > 0.95, (off < 2e-4).mean()
print("SIMULATE OK", f"pinned {worst * 1000:.4f} mm, mapped p99 {np.percentile(dist, 99) * 1000:.3f} mm")
