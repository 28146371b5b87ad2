"""Derive the project's open default body from ``anny`` (default phenotype).

The result is an SMPL-style body (:class:`cape_addon.core.body.Body`): SMPL's 24 joint names and
kinematic tree, joints placed on the anny body where SMPL puts them, a T-pose rest pose, and
skinning weights merged from anny's 104-bone rig onto the 24 joints. Everything comes from the
assets bundled inside the ``anny`` wheel (CC0 MakeHuman data, Apache-2.0 code); nothing is
downloaded. Run ``python -m capenet.body.anny_body OUT.npz`` (``make body``).

Frame: Z up, the body faces −Y, +X is the body's left (anny's frame, the one Blender's SMPL
add-ons use); feet on z = 0, pelvis joint above the origin.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import sys

import numpy as np

from cape_addon.core.bonemap import MPFB_BONES
from cape_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, SMPL_TO_ZUP, Body, forward_kinematics, skin
from cape_addon.core.npzio import load_npz, save_npz
from cape_addon.core.rotations import rotation_between

#: The canonical triangulation of anny's default quads: which diagonal splits each quad.
#: anny triangulates on the fly by the shorter diagonal, so quads whose diagonals are nearly
#: equal flip with the CPU's floating-point rounding (seen: 6 quads between an AVX-512 Xeon and
#: an AVX2 EPYC). Like anny's own ``soma_faces.pt``, the diagonal choice is bundled as data: the
#: one anny 0.6.2 made when the committed body asset was first built (the shipped bundles'
#: topology hash depends on it).
QUAD_SPLIT_PATH = os.path.join(os.path.dirname(__file__), "..", "..", "models", "bodies", "anny_quad_split.npz")

#: SMPL joint → anny bones whose skinning weights it takes (left side; ``.R`` mirrors ``.L``).
#: The first bone (anny's rig is MakeHuman's, ``MPFB_BONES``) gives the joint position, unless
#: ``JOINT_POSITION_BONES`` says otherwise.
JOINT_BONES: dict[str, list[str]] = {
    "Pelvis": [MPFB_BONES["Pelvis"], "pelvis.L", "pelvis.R", "spine05"],
    "L_Hip": [MPFB_BONES["L_Hip"], "upperleg02.L"],
    "L_Knee": [MPFB_BONES["L_Knee"], "lowerleg02.L"],
    "L_Ankle": [MPFB_BONES["L_Ankle"]],
    "L_Foot": ["toe*.L"],
    "Spine1": [MPFB_BONES["Spine1"]],
    "Spine2": [MPFB_BONES["Spine2"], "spine02"],
    "Spine3": [MPFB_BONES["Spine3"]],
    "Neck": [MPFB_BONES["Neck"], "neck02", "neck03"],
    "Head": [MPFB_BONES["Head"], "eye.L", "eye.R"],
    "L_Collar": [MPFB_BONES["L_Collar"], "shoulder01.L"],
    "L_Shoulder": [MPFB_BONES["L_Shoulder"], "upperarm02.L"],
    "L_Elbow": [MPFB_BONES["L_Elbow"], "lowerarm02.L"],
    "L_Wrist": [MPFB_BONES["L_Wrist"], "metacarpal*.L"],
    "L_Hand": ["finger*.L"],
}
#: Where each joint sits: a bone head, or the mean of several bone heads.
JOINT_POSITION_BONES: dict[str, list[str]] = {
    "L_Foot": [f"toe{i}-1.L" for i in range(1, 6)],  # ball of the foot
    "L_Hand": [f"finger{i}-1.L" for i in range(2, 6)],  # knuckles
}


def _mirror_name(name: str) -> str:
    if name.startswith("L_"):
        return "R_" + name[2:]
    if name.startswith("R_"):
        return "L_" + name[2:]
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return name


def _expand(patterns: list[str], labels: list[str]) -> list[int]:
    out = []
    for pat in patterns:
        if "*" in pat:
            pre, post = pat.split("*")
            out += [i for i, lab in enumerate(labels) if lab.startswith(pre) and lab.endswith(post)]
        else:
            out.append(labels.index(pat))
    return out


def bone_to_joint_map(labels: list[str]) -> np.ndarray:
    """(n_bones,) SMPL joint index of every anny bone; raises if a bone is left out or doubled."""
    table = dict(JOINT_BONES)
    for name, bones in JOINT_BONES.items():
        if name.startswith("L_"):
            table[_mirror_name(name)] = [_mirror_name(b) for b in bones]
    owner = np.full(len(labels), -1)
    for jname, pats in table.items():
        for b in _expand(pats, labels):
            if owner[b] >= 0 and owner[b] != SMPL_JOINT_NAMES.index(jname):
                raise ValueError(f"anny bone {labels[b]} mapped twice")
            owner[b] = SMPL_JOINT_NAMES.index(jname)
    if (owner < 0).any():
        raise ValueError(f"anny bones without an SMPL joint: {[labels[i] for i in np.flatnonzero(owner < 0)]}")
    return owner


def _quads_hash(quads: np.ndarray) -> str:
    return "sha256:" + hashlib.sha256(np.ascontiguousarray(quads, dtype="<i4").tobytes()).hexdigest()


def split_quads(quads: np.ndarray, split: np.ndarray) -> np.ndarray:
    """(2Q, 3) triangles of the quads (Q, 4) ``a b c d``: split 0 gives ``a b c, c d a`` (the
    diagonal a–c), split 1 gives ``a b d, d b c`` (b–d), in anny's own vertex order."""
    a, b, c, d = np.asarray(quads, dtype=np.int64).T
    first = np.where(split[:, None] == 0, np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    second = np.where(split[:, None] == 0, np.stack([c, d, a], 1), np.stack([d, b, c], 1))
    return np.stack([first, second], 1).reshape(-1, 3)


def quad_split_of(quads: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(Q,) uint8 diagonal choice (see :func:`split_quads`) that gives ``triangles`` (2Q, 3)."""
    pairs = np.asarray(triangles).reshape(-1, 2, 3)
    hit = [(split_quads(quads, np.full(len(quads), s)).reshape(-1, 2, 3) == pairs).all((1, 2)) for s in (0, 1)]
    if not (hit[0] | hit[1]).all():
        raise ValueError("the triangles are not a split of these quads")
    return hit[1].astype(np.uint8)


def canonical_triangles(quads: np.ndarray, path: str = QUAD_SPLIT_PATH) -> np.ndarray:
    """(2Q, 3) triangles of anny's quads by the bundled diagonal choice, whatever the CPU."""
    d = load_npz(path)
    if str(d["quads_hash"][0]) != _quads_hash(quads):
        raise ValueError(f"{path} was made for other quads than this anny version's (anny 0.6.2 expected)")
    return split_quads(quads, d["split"])


def save_quad_split(quads: np.ndarray, triangles: np.ndarray, path: str = QUAD_SPLIT_PATH) -> None:
    """Store the diagonal choice that turns ``quads`` into ``triangles`` (once, from the asset)."""
    save_npz(path, {"split": quad_split_of(quads, triangles), "quads_hash": np.array([_quads_hash(quads)])})


def load_anny(phenotype: dict | None = None):
    """An anny body (default topology and rig; default phenotype unless ``phenotype`` sets some of
    gender, age, muscle, weight, height, proportions in 0..1): (vertices (V,3) m, faces (F,3),
    heads (B,3) m, parents, labels, weights (V,B)). The faces are anny's quads split by the
    bundled diagonal choice (:data:`QUAD_SPLIT_PATH`), not by anny's rounding-dependent rule."""
    import anny  # imported here: only the asset builder needs it
    import torch

    model = anny.Anny(topology="anny-quads")  # default (bundled) topology and rig, untriangulated
    with torch.no_grad():
        out = model(phenotype_kwargs=dict(phenotype)) if phenotype else model()
    V = out["rest_vertices"][0].double().numpy()
    heads = out["rest_bone_heads"][0].double().numpy()
    faces = canonical_triangles(model.faces.numpy())
    parents = np.asarray(model.bone_parents, dtype=np.int64)
    labels = list(model.bone_labels)
    idx = model.vertex_bone_indices.numpy()
    w = model.vertex_bone_weights.double().numpy()
    W = np.zeros((V.shape[0], len(labels)))
    np.add.at(W, (np.repeat(np.arange(V.shape[0]), idx.shape[1]), idx.ravel()), w.ravel())
    return V, faces, heads, parents, labels, W


def vertex_mirror_map(vertices: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """(V,) index of each vertex's mirror image across x = 0; raises if the mesh is not symmetric."""
    from scipy.spatial import cKDTree

    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    d, idx = cKDTree(vertices).query(mirrored)
    if d.max() > tol or not np.array_equal(idx[idx], np.arange(len(idx))):
        raise ValueError(f"mesh is not left/right symmetric (worst mirror distance {d.max():.2e} m)")
    return idx


def t_pose_rotations(heads: np.ndarray, parents: np.ndarray, labels: list[str]) -> np.ndarray:
    """World-axis rotations (n_bones, 3, 3) that bring anny's A-pose arms into a T-pose.

    Upper arm, forearm and hand of each side are turned, root to tip, by the smallest rotation
    that lays the bone chain along ±X (horizontal, sideways), as SMPL's rest pose has them.
    """
    R = np.tile(np.eye(3), (len(labels), 1, 1))
    chain = [("upperarm01", "lowerarm01"), ("lowerarm01", "wrist"), ("wrist", "finger3-1")]
    for side, sx in (("L", 1.0), ("R", -1.0)):
        for bone, tip in chain:
            T = forward_kinematics(heads, parents, R[None])
            posed = T[0, :, :3, :3] @ heads[:, :, None]
            posed = posed[..., 0] + T[0, :, :3, 3]
            b, t = labels.index(f"{bone}.{side}"), labels.index(f"{tip}.{side}")
            # rotation in world axes applied at the bone: local = G_parent^-1 * world * G_parent
            world = rotation_between(posed[t] - posed[b], np.array([sx, 0.0, 0.0]))
            Gp = T[0, parents[b], :3, :3]
            R[b] = Gp.T @ world @ Gp @ R[b]
    return R


def build_default_body(phenotype: dict | None = None) -> Body:
    """The open default body (or another anny phenotype), deterministic; see the module docstring."""
    V, faces, heads, parents, labels, W = load_anny(phenotype)
    # 1. exact left/right symmetry (anny is symmetric to ~1e-5 m; make it exact)
    mirror = vertex_mirror_map(V)
    M = np.array([-1.0, 1.0, 1.0])
    V = 0.5 * (V + V[mirror] * M)
    bone_mirror = np.array([labels.index(_mirror_name(l)) for l in labels])
    heads = 0.5 * (heads + heads[bone_mirror] * M)
    W = 0.5 * (W + W[mirror][:, bone_mirror])
    # 2. T-pose with anny's own rig
    R = t_pose_rotations(heads, parents, labels)
    T = forward_kinematics(heads, parents, R[None])
    V = skin(V, W, T)[0]
    heads = (np.einsum("bik,bk->bi", T[0, :, :3, :3], heads) + T[0, :, :3, 3])
    # 3. SMPL joints and merged weights
    owner = bone_to_joint_map(labels)
    J = len(SMPL_JOINT_NAMES)
    joints = np.zeros((J, 3))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        side_free = name if not name.startswith("R_") else _mirror_name(name)
        pos_bones = JOINT_POSITION_BONES.get(side_free)
        bones = pos_bones if pos_bones else JOINT_BONES[side_free][:1]
        if name.startswith("R_"):
            bones = [_mirror_name(b) for b in bones]
        joints[j] = heads[[labels.index(b) for b in bones]].mean(0)
    weights = np.zeros((V.shape[0], J))
    np.add.at(weights.T, owner, W.T)
    weights /= weights.sum(1, keepdims=True)
    # 4. feet on the floor, pelvis above the origin
    shift = np.array([-joints[0, 0], -joints[0, 1], -V[:, 2].min()])
    V = V + shift
    joints = joints + shift
    # re-symmetrise what the T-pose arithmetic may have nudged at round-off level
    V = 0.5 * (V + V[mirror] * M)
    jm = np.array([SMPL_JOINT_NAMES.index(_mirror_name(n)) for n in SMPL_JOINT_NAMES])
    joints = 0.5 * (joints + joints[jm] * M)
    weights = 0.5 * (weights + weights[mirror][:, jm])
    body = Body(
        vertices=V, faces=faces, joints=joints, parents=np.array(SMPL_PARENTS), joint_names=SMPL_JOINT_NAMES,
        weights=weights, smpl_to_body=SMPL_TO_ZUP.copy(),
    )
    body.validate("anny default body")
    return body


#: the phenotypes whose shapes span the body asset's linear shape space (the fit's first
#: registration step, :func:`cape_addon.core.fit.fit_shape`): each axis at its ends (age from a
#: teenager, 0.45, to old age), and the pairs that shape the torso most (gender with weight,
#: muscle and age); the default phenotype is the rest of each
SHAPE_PHENOTYPES: tuple[dict, ...] = (
    *({k: v} for k, ends in {"gender": (0.0, 1.0), "weight": (0.0, 1.0), "muscle": (0.0, 1.0), "age": (0.45, 1.0),
                             "height": (0.0, 1.0), "proportions": (0.0, 1.0)}.items() for v in ends),
    *({"gender": g, "weight": w} for g in (0.0, 1.0) for w in (0.0, 1.0)),
    *({"gender": g, "muscle": m, "weight": 0.5} for g in (0.0, 1.0) for m in (0.0, 1.0)),
    *({"gender": g, "age": 1.0, "weight": w} for g in (0.0, 1.0) for w in (0.2, 0.9)),
)
#: how many directions the asset keeps (99 % of the phenotypes' residual energy)
SHAPE_DIRECTIONS = 10


def shape_space(base: Body, phenotypes=SHAPE_PHENOTYPES, k: int = SHAPE_DIRECTIONS) -> tuple[np.ndarray, np.ndarray]:
    """The linear shape space of ``base``: what the fit's skeleton alignment cannot explain.

    For each phenotype, ``base`` is aligned to that phenotype's skeleton and girth
    (:func:`cape_addon.core.fit.align_body`, exactly as the fit aligns it to a user's mesh); the
    residual (the phenotype's vertices minus the aligned body's, carried back into ``base``'s
    frame by the inverse of the alignment's per-vertex maps) is one sample. The principal
    directions of these residuals (through zero: ``base`` itself is the origin) are the space.

    Returns:
        (directions (k, V, 3) unit norm over all coordinates, sd (k,) metres: each coefficient's
        root mean square over the phenotypes, the fit's prior spread).
    """
    from cape_addon.core.fit import align_body

    R = []
    for p in phenotypes:
        B = build_default_body(p)
        joints = {n: B.joints[i] for i, n in enumerate(SMPL_JOINT_NAMES)}
        Va, Mv, _ = align_body(base, joints, B.vertices, B.weights, list(SMPL_JOINT_NAMES))
        R.append(np.linalg.solve(Mv, (B.vertices - Va)[..., None])[..., 0].ravel())
    R = np.asarray(R)
    # principal directions from the small Gram matrix (n × n), signs fixed: reproducible
    lam, U = np.linalg.eigh(R @ R.T)
    order = np.argsort(lam)[::-1][:k]
    S = np.sqrt(np.maximum(lam[order], 0.0))
    D = (U[:, order].T @ R) / S[:, None]
    D *= np.sign(D[np.arange(k), np.abs(D).argmax(1)])[:, None]
    return D.reshape(k, -1, 3), S / np.sqrt(len(R))


def build_body_asset() -> Body:
    """The committed asset (``make body``): the default body with its shape space."""
    body = build_default_body()
    body.shape_directions, body.shape_sd = shape_space(body)
    body.validate("anny default body")
    return body


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="output .npz path")
    args = ap.parse_args(argv)
    body = build_body_asset()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    body.save(args.out)
    ext = body.vertices.max(0) - body.vertices.min(0)
    print(f"wrote {args.out}: {body.n_vertices} vertices, {len(body.faces)} triangles, "
          f"extent {ext.round(3).tolist()} m, {body.topology_hash[:23]}, {len(body.shape_sd)} shape directions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
