"""The fit of a bundle body to a mesh of another topology, stored on the mesh as attributes
(saved with the .blend, removed by Clear)."""
from __future__ import annotations

import json

import numpy as np

from ...core.body import SMPL_JOINT_NAMES, topology_hash
from ...core.bonemap import auto_bone_map
from ...core.dressing import DressError
from ...core.fit import Fit, FitError, fit_correspondence
from . import scene

ATTR = {"tri": ("cape_fit_tri", "INT"), "bary": ("cape_fit_bary", "FLOAT_VECTOR"),
        "m0": ("cape_fit_m0", "FLOAT_VECTOR"), "m1": ("cape_fit_m1", "FLOAT_VECTOR"),
        "m2": ("cape_fit_m2", "FLOAT_VECTOR"), "valid": ("cape_fit_valid", "BOOLEAN")}


def same_topology(obj, bundle) -> bool:
    tri = scene.triangles(obj.data)
    return (len(obj.data.vertices) == bundle.vertex_count and tri is not None
            and topology_hash(tri) == bundle.manifest["topology_hash"])


def full_bone_map(arm, bone_map: dict[str, str]) -> dict[str, str]:
    """``bone_map`` completed with any other SMPL joint found by name (ankles, wrists, head,
    ...: more joints, a better fit)."""
    m = auto_bone_map([b.name for b in arm.data.bones], list(SMPL_JOINT_NAMES))
    m.update(bone_map)
    return {j: b for j, b in m.items() if b in arm.data.bones}


def fit_mesh(obj, bundle, bone_map: dict[str, str]) -> Fit:
    """Fit the bundle body to ``obj`` in its rest pose and store the result on the mesh.
    Raises DressError with the reason; changes nothing then."""
    arm = scene.armature_of(obj)
    bone_map = full_bone_map(arm, bone_map)
    need = ["Pelvis"] + list(bundle.condition_joints)
    missing = [j for j in need if j not in bone_map]
    if missing:
        raise DressError(f"bone map incomplete: {', '.join(missing)} not mapped (CAPE panel ▸ Bone Map)")
    tri = scene.surface_triangles(obj.data)  # quads and n-gons as they are (the mesh keeps its faces)
    A = scene.arm_to_mesh(obj, arm)
    joints = {j: A[:3, :3] @ np.array(arm.data.bones[b].head_local) + A[:3, 3] for j, b in bone_map.items()}
    # skinning weights of the mesh's own vertex groups, per SMPL joint (for the girth ratios)
    order = list(bone_map)
    W = scene.vertex_group_weights(obj, [bone_map[j] for j in order])
    try:
        fit = fit_correspondence(bundle.body, bundle.manifest["topology_hash"], scene.rest_coords(obj), tri, joints,
                                 W if W.any() else None, order)
    except FitError as exc:
        raise DressError(str(exc)) from exc
    store(obj, fit)
    return fit


def store(obj, fit: Fit) -> None:
    me = obj.data
    a = fit.arrays()
    M = a["M"].reshape(-1, 3, 3)
    values = {"tri": a["tri"], "bary": a["bary"], "m0": M[:, 0], "m1": M[:, 1], "m2": M[:, 2], "valid": a["valid"]}
    for key, (name, kind) in ATTR.items():
        if name in me.attributes:
            me.attributes.remove(me.attributes[name])
        at = me.attributes.new(name, kind, "POINT")
        field = "value" if kind in ("INT", "BOOLEAN") else "vector"
        at.data.foreach_set(field, np.ascontiguousarray(values[key]).ravel())
    info = dict(fit.info, topology_hash=fit.topology_hash)
    obj.cape.fit_info = json.dumps(info)


def needs_fit(obj, bundle) -> bool:
    """Whether dressing ``obj`` needs a fit made first: another topology and no fit stored for
    this bundle (the one test the Dress operator and ``bake_anim.py`` share)."""
    return not same_topology(obj, bundle) and stored_fit(obj, bundle) is None


def stored_fit(obj, bundle) -> Fit | None:
    """The fit stored on the mesh, if it is there and belongs to this bundle and vertex count."""
    me = obj.data
    if not obj.cape.fit_info or any(name not in me.attributes for name, _ in ATTR.values()):
        return None
    info = json.loads(obj.cape.fit_info)
    if info.get("topology_hash") != bundle.manifest["topology_hash"] or info.get("vertices") != len(me.vertices):
        return None
    n = len(me.vertices)
    out = {}
    for key, (name, kind) in ATTR.items():
        at = me.attributes[name]
        if kind == "INT":
            buf = np.empty(n, np.int32)
            at.data.foreach_get("value", buf)
        elif kind == "BOOLEAN":
            buf = np.empty(n, bool)
            at.data.foreach_get("value", buf)
        else:
            buf = np.empty(n * 3, np.float32)
            at.data.foreach_get("vector", buf)
            buf = buf.reshape(n, 3)
        out[key] = buf
    M = np.stack([out["m0"], out["m1"], out["m2"]], axis=1)
    return Fit.from_arrays({"tri": out["tri"], "bary": out["bary"], "M": M, "valid": out["valid"]},
                           info["topology_hash"], info)


def clear_fit(obj) -> None:
    me = obj.data
    for name, _ in ATTR.values():
        if name in me.attributes:
            me.attributes.remove(me.attributes[name])
    obj.cape.fit_info = ""
