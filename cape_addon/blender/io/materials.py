"""Garments as materials: the dressed mesh split into skin, top and bottom.

Each dressing (Dress, ``bake_anim.py --materials``) reads the split off the decoded clothing in
the rest pose (:mod:`cape_addon.core.materials`) and writes it as

* vertex groups ``CAPE_top`` and ``CAPE_bottom``, weighted by coverage;
* material slots ``CAPE_top`` and ``CAPE_bottom`` (and ``CAPE_skin`` where the mesh had no
  material at all) with the garment faces assigned; every other face keeps the material it had,
  so a user's own materials stay and their own garment materials can be dropped into the slots.

Material indices cannot animate, so the split is fixed for a dressing; dressing again updates
it. Clear removes the groups and the slots the extension added and restores every face's own
material (kept in the face attribute ``cape_material_orig`` meanwhile, and updated at each
dressing and at Clear from what the faces outside the garment slots show then: a material the user
gave a face after dressing stays). The slots are found by their material's name, else, where the
user dropped their own material into one, at the index recorded when last dressed.
"""
from __future__ import annotations

import json

import bpy
import numpy as np

from ...core.dressing import clamp_outside, rest_pose_features
from ...core.materials import BOTTOM, TOP, face_garments, garment_weights

SKIN = "CAPE_skin"
ORIG_ATTR = "cape_material_orig"
#: viewport / Workbench colours, and the base colour of the node materials (Cycles, EEVEE)
COLOURS = {SKIN: (0.86, 0.72, 0.62, 1.0), TOP: (0.22, 0.38, 0.62, 1.0), BOTTOM: (0.30, 0.30, 0.34, 1.0)}


def _material(name: str):
    """The material ``name`` (made once, then the user's to change)."""
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = COLOURS[name]
        mat.use_nodes = True
        bsdf = mat.node_tree.nodes.get("Principled BSDF")
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = COLOURS[name]
    return mat


def _record(obj) -> dict:
    """What :func:`apply` added: {"slots": [names], "index": {name: the slot's index when last
    dressed}, "index_attribute": whether the mesh had its own ``material_index`` attribute before}."""
    rec = json.loads(obj.cape.material_slots or '{"slots": [], "index_attribute": true}')
    rec.setdefault("index", {})
    return rec


def _slot(me, name: str, rec: dict) -> int | None:
    """The index of the slot the extension added as ``name``: the slot whose material has that
    name, else (the user dropped their own material into it) the slot at its recorded index."""
    i = next((i for i, m in enumerate(me.materials) if m is not None and m.name == name), None)
    if i is None and name in rec["slots"]:
        j = rec["index"].get(name)
        i = j if j is not None and j < len(me.materials) else None
    return i


def garment_split(obj, dresser, z: np.ndarray, outfit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(top, bottom) weights (Vt,) on the mesh's vertices: the rest-pose decode of the bundle body
    with the object's z, outfit and strength (Keep Outside as set), through the fit for a mesh
    of another topology."""
    bundle = dresser.bundle
    d = dresser.decoder.decode(z[None], rest_pose_features(len(bundle.condition_joints)), outfit[None])
    if obj.cape.keep_outside:
        d = clamp_outside(d, bundle.body.normals)
    top, bottom = garment_weights(bundle.body, obj.cape.strength * d[0])
    if dresser.fit is not None:
        top, bottom = dresser.fit.interpolate(top, bundle.body.faces), dresser.fit.interpolate(bottom, bundle.body.faces)
    return top, bottom


def apply(obj, top: np.ndarray, bottom: np.ndarray) -> None:
    """Write the split (vertex groups, material slots, face materials); see the module doc."""
    me = obj.data
    for name, w in ((TOP, top), (BOTTOM, bottom)):
        vg = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        vg.remove(list(range(len(me.vertices))))
        for i in np.flatnonzero(w > 1e-3):
            vg.add([int(i)], float(w[i]), "REPLACE")
    n = len(me.polygons)
    current = np.zeros(n, np.int32)
    me.polygons.foreach_get("material_index", current)
    if ORIG_ATTR not in me.attributes:  # the first dressing: keep every face's own material
        rec = {"slots": [], "index": {}, "index_attribute": "material_index" in me.attributes}
        me.attributes.new(ORIG_ATTR, "INT", "FACE").data.foreach_set("value", current)
        if len(me.materials) == 0:  # skin needs a slot of its own, or it would show the top's
            rec["index"][SKIN] = len(me.materials)
            me.materials.append(_material(SKIN))
            rec["slots"].append(SKIN)
    else:
        rec = _record(obj)
    for name in (TOP, BOTTOM):
        if _slot(me, name, rec) is None:
            me.materials.append(_material(name))
            if name not in rec["slots"]:
                rec["slots"].append(name)
    rec["index"] = {name: _slot(me, name, rec) for name in rec["slots"]}
    obj.cape.material_slots = json.dumps(rec)
    top_i, bottom_i = rec["index"][TOP], rec["index"][BOTTOM]
    orig = _own_materials(me, current, (top_i, bottom_i))
    label = face_garments([p.vertices[:] for p in me.polygons], top, bottom)
    index = np.where(label == 1, top_i, np.where(label == 2, bottom_i, orig)).astype(np.int32)
    me.polygons.foreach_set("material_index", index)
    me.update()


def _own_materials(me, current: np.ndarray, garment_slots) -> np.ndarray:
    """(F,) each face's own material index, kept in :data:`ORIG_ATTR` (updated): what it shows
    now (``current``) where that is not one of the ``garment_slots`` (the user may have given it
    another since the last dressing), else the one kept from before."""
    orig = np.zeros(len(current), np.int32)
    me.attributes[ORIG_ATTR].data.foreach_get("value", orig)
    own = ~np.isin(current, [i for i in garment_slots if i is not None])
    orig[own] = current[own]
    me.attributes[ORIG_ATTR].data.foreach_set("value", orig)
    return orig


def clear(obj) -> None:
    """Undo :func:`apply`: the faces' own materials back, the added slots and groups removed."""
    me = obj.data
    rec = _record(obj)
    if ORIG_ATTR in me.attributes:
        current = np.zeros(len(me.polygons), np.int32)
        me.polygons.foreach_get("material_index", current)
        orig = _own_materials(me, current, (_slot(me, TOP, rec), _slot(me, BOTTOM, rec)))
        me.polygons.foreach_set("material_index", orig)
        me.attributes.remove(me.attributes[ORIG_ATTR])
        if not rec["index_attribute"] and not orig.any() and "material_index" in me.attributes:
            me.attributes.remove(me.attributes["material_index"])  # Blender made it for our indices
    # the highest first; popping a slot moves the faces of the slots after it down one
    for i in sorted({_slot(me, name, rec) for name in rec["slots"]} - {None}, reverse=True):
        me.materials.pop(index=i)
    obj.cape.material_slots = ""
    for name in (TOP, BOTTOM):
        vg = obj.vertex_groups.get(name)
        if vg is not None:
            obj.vertex_groups.remove(vg)
    me.update()
