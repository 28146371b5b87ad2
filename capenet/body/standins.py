"""Stand-in target bodies for dressing tests, made without any licensed asset: the open body
(or another anny phenotype) remeshed to another topology with its skin weights transferred.
A real user brings SMPL, SMPL-X or MakeHuman meshes; these have the same kind of difference
from the bundle's body (other vertices, other triangles, other proportions).
"""
from __future__ import annotations

import numpy as np

from cape_addon.core.body import Body
from cape_addon.core.geometry import closest_points_on_mesh, mesh_edges

from ..mesh import DECIMATION_CACHE, cached_decimation


def subdivided(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision: every triangle (F, 3) into four, a new vertex at the middle of
    every edge. Returns (V + E, 3) vertices (the originals first) and (4F, 3) triangles."""
    f = np.asarray(faces, np.int64)
    sides = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)  # (3F, 2): ab, bc, ca
    e, side = np.unique(sides, axis=0, return_inverse=True)  # the edges as mesh_edges gives them
    ab, bc, ca = (len(vertices) + side.reshape(-1)).reshape(3, -1)
    a, b, c = f.T
    out = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.concatenate([vertices, 0.5 * (vertices[e[:, 0]] + vertices[e[:, 1]])]), out


def remesh(body: Body, n_vertices: int, relax: int = 2) -> Body:
    """``body`` with about ``n_vertices`` new vertices on its surface.

    Quadric decimation to ``n_vertices`` (of the midpoint-subdivided body where it asks for more
    vertices than the body has), then ``relax`` rounds of moving every vertex to the centroid of
    its neighbours and back onto the original surface, so no vertex sits where an original one
    did; skinning weights are interpolated from the original triangles.
    """
    src, src_faces = body.vertices, body.faces
    while len(src) < n_vertices:
        src, src_faces = subdivided(src, src_faces)
    keep, faces = cached_decimation(src, src_faces, n_vertices, DECIMATION_CACHE)
    V = src[keep].copy()
    n = len(V)
    e = mesh_edges(faces)
    deg = np.bincount(e.ravel(), minlength=n).astype(float)
    for _ in range(relax):
        acc = np.zeros_like(V)
        np.add.at(acc, e[:, 0], V[e[:, 1]])
        np.add.at(acc, e[:, 1], V[e[:, 0]])
        V = 0.5 * V + 0.5 * acc / deg[:, None]
        tri, bary, _ = closest_points_on_mesh(V, body.vertices, body.faces)
        V = np.einsum("vk,vkd->vd", bary, body.vertices[body.faces[tri]])
    tri, bary, _ = closest_points_on_mesh(V, body.vertices, body.faces)
    W = np.einsum("vk,vkj->vj", bary, body.weights[body.faces[tri]])
    W /= W.sum(1, keepdims=True)
    out = Body(vertices=V, faces=faces.astype(np.int64), joints=body.joints.copy(), parents=body.parents.copy(),
               joint_names=body.joint_names, weights=W, smpl_to_body=body.smpl_to_body.copy())
    out.validate("remeshed body")
    return out


def smpl_fbx_names(joint_names) -> list[str]:
    """Bone names as SMPL's FBX rigs spell them (``m_avg_L_Hip``)."""
    return [f"m_avg_{n}" for n in joint_names]


SMPLX_NAMES = {
    "Pelvis": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Spine3": "spine3", "Neck": "neck", "Head": "head",
    "L_Hip": "left_hip", "R_Hip": "right_hip", "L_Knee": "left_knee", "R_Knee": "right_knee",
    "L_Ankle": "left_ankle", "R_Ankle": "right_ankle", "L_Foot": "left_foot", "R_Foot": "right_foot",
    "L_Collar": "left_collar", "R_Collar": "right_collar", "L_Shoulder": "left_shoulder", "R_Shoulder": "right_shoulder",
    "L_Elbow": "left_elbow", "R_Elbow": "right_elbow", "L_Wrist": "left_wrist", "R_Wrist": "right_wrist",
    "L_Hand": "left_index1", "R_Hand": "right_index1",
}


def smplx_names(joint_names) -> list[str]:
    return [SMPLX_NAMES[n] for n in joint_names]
