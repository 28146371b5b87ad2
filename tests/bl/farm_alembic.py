"""Alembic files of the farm bake against plain bake_anim.py runs of the same shots: the same
vertex positions at every baked frame (read back through Blender's Alembic importer).

    python farm_alembic.py FARM.abc PLAIN.abc START END [FARM.abc PLAIN.abc START END ...]

Needs only bpy (no add-on): the files are read as any Alembic consumer would.
"""
import sys

import bpy
import numpy as np

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
assert len(args) % 4 == 0 and args, args


def imported(abc):
    existing = set(bpy.data.objects)
    bpy.ops.wm.alembic_import(filepath=abc, as_background_job=False)
    (ob,) = [o for o in bpy.data.objects if o not in existing and o.type == "MESH"]
    return ob


def world(ob) -> np.ndarray:
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
    finally:
        ev.to_mesh_clear()
    m = np.array(ev.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


scn = bpy.context.scene
shots = []
for k in range(0, len(args), 4):
    farm, plain, a, b = imported(args[k]), imported(args[k + 1]), int(args[k + 2]), int(args[k + 3])
    frames = []
    for f in range(a, b + 1):
        scn.frame_set(f)
        x, y = world(farm), world(plain)
        assert x.shape == y.shape and x.shape[0] > 1000 and np.isfinite(x).all(), (args[k], f, x.shape, y.shape)
        d = float(np.abs(x - y).max())
        assert d < 1e-6, f"{args[k]} frame {f}: {d:.3g} m from {args[k + 1]}"
        frames.append(x)
    assert np.abs(frames[0] - frames[-1]).max() > 1e-3, f"{args[k]}: the same positions on every frame"
    print(f"{args[k]}: frames {a}-{b} as the plain bake", flush=True)
    shots.append(frames[0])
for i in range(1, len(shots)):  # each shot its own bake (not one file read twice)
    assert shots[i].shape != shots[0].shape or np.abs(shots[i] - shots[0]).max() > 1e-3
print("FARM ALEMBIC OK")
