"""Which vertices of a dressed body wear the top and which the bottom (numpy only, no bpy).

The split is read off the decoded clothing itself, in the rest pose: a vertex the clothing
moves by more than :data:`CLOTHED_M` carries cloth (with a soft ramp over a millimetre), and the body part it belongs to by its skinning weights says which garment: arms and the
torso above the hips wear the top, the legs and the torso below wear the bottom. The boundary on
the torso lies :data:`HEM_ABOVE_HIPS` above the hip joints, along the body's spine: a shirt hem
hangs over a waistband, so the visible cloth between them is the top's. So a style code that
gives trouser legs gives trouser (bottom) weights there, whatever the outfit label says.

A bare patch smaller than :data:`PATCH_MAX_M2` that the clothing surrounds counts as clothed:
the cloth lies on the skin there (within :data:`CLOTHED_M`), it has no hole. A threshold on the
displacement alone showed such spots as skin on the trousers and shirts: 100 prior samples of the
shipped model in the rest pose had 39 of them, 1–105 cm², each inside one garment (a tight code
gave five on the thighs). In the simulated test frames every bare patch the clothing surrounds
below 120 cm² is a hole of the mapping under a loose shirt (23–57 cm²), cloth too. Likewise a
clothed patch smaller than that which bare skin surrounds is skin: the decoded garments are one
piece of thousands of cm², but where the code leaves a hem's length open the decoder can leave a
faint ring below it (48 rest-pose samples of the two outfits with shorts had five, 7–46 cm²:
the band on the thigh in the demo's shorts).
"""
from __future__ import annotations

import numpy as np

from .geometry import enclosed_patches, mesh_edges, vertex_areas

#: displacement (m) from which a vertex counts as clothed (ramp from half a millimetre below to
#: half above; simulated cloth lies at least 2 mm out, bare skin decodes to a few hundredths)
CLOTHED_M = 0.001
#: height (m) of the top/bottom boundary above the hip joints, along the spine
HEM_ABOVE_HIPS = 0.03
#: bare patches (m²) below this area with clothing all around are cloth on the skin, and clothed ones
#: with skin all around are skin (100 cm²; on the default body a bare band 4 cm high between a top
#: and a bottom is about 280 cm², a hand beyond a long sleeve 400 cm²)
PATCH_MAX_M2 = 0.01
ARM_JOINTS = ("L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand")
LEG_JOINTS = ("L_Hip", "R_Hip", "L_Knee", "R_Knee", "L_Ankle", "R_Ankle", "L_Foot", "R_Foot")
TOP, BOTTOM = "CAPE_top", "CAPE_bottom"


def garment_weights(body, disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(top (V,), bottom (V,)) coverage weights in [0, 1] for rest-pose displacements (V, 3)
    metres of ``body`` (a :class:`cape_addon.core.body.Body`, bundle frame); they add up to the
    vertex's clothed weight."""
    idx = {n: i for i, n in enumerate(body.joint_names)}
    W = body.weights
    arm = W[:, [idx[n] for n in ARM_JOINTS if n in idx]].sum(1)
    leg = W[:, [idx[n] for n in LEG_JOINTS if n in idx]].sum(1)
    torso = np.clip(1.0 - arm - leg, 0.0, 1.0)
    J = body.joints
    up = J[idx["Spine1"]] - J[idx["Pelvis"]]
    up = up / max(np.linalg.norm(up), 1e-9)
    hips = 0.5 * (J[idx["L_Hip"]] + J[idx["R_Hip"]])
    h = (body.vertices - hips) @ up
    above = np.clip((h - HEM_ABOVE_HIPS) / 0.02 + 0.5, 0.0, 1.0)
    clothed = np.clip((np.linalg.norm(disp, axis=-1) - CLOTHED_M) / 0.001 + 0.5, 0.0, 1.0)
    edges, area = mesh_edges(body.faces), vertex_areas(body.vertices, body.faces)
    clothed[enclosed_patches(edges, clothed < 0.5, area, PATCH_MAX_M2)] = 1.0  # cloth on the skin
    clothed[enclosed_patches(edges, clothed >= 0.5, area, PATCH_MAX_M2)] = 0.0  # stray cloth
    top_share = np.clip(arm + torso * above, 0.0, 1.0)
    return clothed * top_share, clothed * (1.0 - top_share)


def face_garments(faces, top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """(F,) int8 per polygon: 0 skin, 1 top, 2 bottom, by the mean of its vertices' weights
    (``faces``: a list of vertex index sequences, any polygon sizes, or an (F, k) array)."""
    t = np.array([top[list(f)].mean() for f in faces]) if not isinstance(faces, np.ndarray) else top[faces].mean(1)
    b = np.array([bottom[list(f)].mean() for f in faces]) if not isinstance(faces, np.ndarray) else bottom[faces].mean(1)
    out = np.zeros(len(t), np.int8)
    out[(t >= 0.5) & (t >= b)] = 1
    out[(b >= 0.5) & (b > t)] = 2
    return out
