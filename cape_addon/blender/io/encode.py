"""Clear (undo everything the extension did to a mesh) and Encode (the code of a clothed mesh)."""
from __future__ import annotations

import numpy as np

from ...core.dressing import DressError, fit_strength, rest_pose_features
from ...core.runtime import encode
from . import scene, shapekeys, state
from .dresser import make_dresser, outfit_vector, quietly, set_live, set_z

# ------------------------------------------------------------------ clear / encode
def clear(obj) -> None:
    """Remove every shape key, keyframe and setting-driven effect the extension made."""
    from . import fitting, materials

    s = obj.cape
    set_live(obj, False)
    shapekeys.remove_keys(obj, s, shapekeys.our_keys(obj))
    fitting.clear_fit(obj)
    materials.clear(obj)
    s.baked, s.baked_start, s.baked_end, s.baked_settings, s.status = False, 0, -1, "", ""


def encode_from(obj, src) -> tuple[np.ndarray, float]:
    """Set z (and strength) so the decoder reproduces the garment of ``src`` (same topology,
    rest pose), without their updates: the caller refreshes the preview once. Returns (z, strength)."""
    if src is None or src.type != "MESH":
        raise DressError("pick a source mesh (a clothed registration in the rest pose)")
    if src == obj:
        raise DressError("the source must be another mesh than the dressed body")
    d, _ = make_dresser(obj)
    if len(src.data.vertices) != d.bundle.vertex_count:
        raise DressError(f"source {src.name} has {len(src.data.vertices)} vertices, the bundle needs {d.bundle.vertex_count}")
    tri = scene.triangles(src.data)
    if tri is None or not np.array_equal(tri, scene.triangles(obj.data)):
        raise DressError(f"source {src.name} does not have the body's triangle list (topology)")
    disp_mesh = scene.rest_coords(src).astype(np.float64) - d.rest_vertices
    disp = d.to_bundle(disp_mesh)[None].astype(np.float32)
    mean, _ = encode(d.bundle, disp, threads=state.threads())
    z = mean[0]
    onehot = outfit_vector(obj, d.bundle)
    rec = d.decoder.decode(z, rest_pose_features(len(d.bundle.condition_joints)), onehot)[0]
    strength = fit_strength(rec, disp[0])
    set_z(obj, z)
    with quietly(obj) as s:
        s.strength = strength
    return z, strength
