"""The body model: an SMPL-style 24-joint skinned mesh (numpy only, no bpy, no torch).

A body asset is an ``.npz`` file with

=================  ===========  ==========================================================
``vertices``       (V, 3) f4    rest-pose (T-pose) vertices, metres, body frame
``faces``          (F, 3) i4    triangles, counter-clockwise seen from outside
``joints``         (24, 3) f4   rest joint positions, metres, body frame
``parents``        (24,) i4     parent joint index, -1 for the root; parents precede children
``joint_names``    (24,) str    SMPL joint names (``Pelvis``, ``L_Hip``, ...)
``weights``        (V, 24) f4   linear-blend-skinning weights, rows sum to 1
``smpl_to_body``   (3, 3) f4    rotation taking SMPL-frame vectors (Y up, facing +Z) into the
                                body frame; identity for an SMPL-frame body
=================  ===========  ==========================================================

Pose parameters follow SMPL: 24 axis-angle vectors (72 values), each the rotation of a joint
relative to its parent, about axes of the SMPL frame (every SMPL joint's rest orientation is the
identity). :func:`smpl_pose_to_rotmats` expresses them in the body frame, where
:func:`forward_kinematics` and :func:`skin` use them.
"""
from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass

import numpy as np

from .npzio import load_npz, save_npz
from .rotations import axis_angle_to_matrix, change_of_frame
from .errors import InputError

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle",
    "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)
#: SMPL indices of the 14 joints CAPE conditions on, in the order of the 126-d pose input.
CONDITION_JOINTS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 9, 12, 13, 14, 16, 17, 18, 19)
CONDITION_JOINT_NAMES: tuple[str, ...] = tuple(SMPL_JOINT_NAMES[i] for i in CONDITION_JOINTS)
#: SMPL index of each joint's mirror image (left <-> right).
SMPL_MIRROR: tuple[int, ...] = tuple(
    SMPL_JOINT_NAMES.index(n.replace("L_", "#").replace("R_", "L_").replace("#", "R_"))
    for n in SMPL_JOINT_NAMES
)
#: Rotation taking SMPL-frame vectors (Y up, facing +Z) to a Z-up frame facing -Y (Blender).
SMPL_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def topology_hash(faces: np.ndarray) -> str:
    """SHA-256 of the triangle list as little-endian int32, row-major: ``sha256:<hex>``."""
    f = np.ascontiguousarray(np.asarray(faces), dtype="<i4")
    return "sha256:" + hashlib.sha256(f.tobytes()).hexdigest()


@dataclass
class Body:
    """A skinned body. Shapes: V vertices, F triangles, J joints (24 for SMPL-style bodies)."""

    vertices: np.ndarray  # (V, 3) float64 metres
    faces: np.ndarray  # (F, 3) int64
    joints: np.ndarray  # (J, 3) float64 metres
    parents: np.ndarray  # (J,) int64
    joint_names: tuple[str, ...]
    weights: np.ndarray  # (V, J) float64
    smpl_to_body: np.ndarray  # (3, 3) float64
    #: optional linear shape space of the rest mesh (the fit's first registration step): K unit
    #: directions (K, V, 3) in the body frame and each coefficient's prior sd (K,) metres
    shape_directions: np.ndarray | None = None
    shape_sd: np.ndarray | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """(V, 3) float32 unit vertex normals of the rest vertices (area-weighted; computed once)."""
        from .geometry import vertex_normals

        return vertex_normals(self.vertices, self.faces).astype(np.float32)

    @property
    def topology_hash(self) -> str:
        return topology_hash(self.faces)

    # ------------------------------------------------------------------ io
    @classmethod
    def load(cls, path: str | os.PathLike) -> "Body":
        """Load and check a body asset; raises ``ValueError`` naming the first defect."""
        try:
            d = load_npz(path)
        except FileNotFoundError:
            raise
        except Exception as exc:  # zipfile.BadZipFile, ValueError from a pickle request, ...
            raise ValueError(f"body asset {os.fspath(path)!r} is not a readable npz file: {exc}") from exc
        missing = [k for k in ("vertices", "faces", "joints", "parents", "joint_names", "weights", "smpl_to_body") if k not in d]
        if missing:
            raise ValueError(f"body asset {os.fspath(path)!r} lacks {', '.join(missing)}")
        body = cls(
            vertices=d["vertices"].astype(np.float64),
            faces=d["faces"].astype(np.int64),
            joints=d["joints"].astype(np.float64),
            parents=d["parents"].astype(np.int64),
            joint_names=tuple(str(n) for n in d["joint_names"]),
            weights=d["weights"].astype(np.float64),
            smpl_to_body=d["smpl_to_body"].astype(np.float64),
            shape_directions=d["shape_directions"].astype(np.float64) if "shape_directions" in d else None,
            shape_sd=d["shape_sd"].astype(np.float64) if "shape_sd" in d else None,
        )
        body.validate(os.fspath(path))
        return body

    def save(self, path: str | os.PathLike) -> None:
        """Write the asset (float32 geometry, int32 indices), reproducibly."""
        arrays = {
            "vertices": self.vertices.astype(np.float32),
            "faces": self.faces.astype(np.int32),
            "joints": self.joints.astype(np.float32),
            "parents": self.parents.astype(np.int32),
            "joint_names": np.array(self.joint_names, dtype="<U32"),
            "weights": self.weights.astype(np.float32),
            "smpl_to_body": self.smpl_to_body.astype(np.float32),
        }
        if self.shape_directions is not None:
            arrays["shape_directions"] = self.shape_directions.astype(np.float32)
            arrays["shape_sd"] = np.asarray(self.shape_sd).astype(np.float32)
        save_npz(path, arrays)

    def validate(self, where: str = "body") -> None:
        """Raise ``ValueError`` for the first inconsistency found."""
        V, J = self.vertices.shape[0], self.joints.shape[0]
        checks = [
            (self.vertices.ndim == 2 and self.vertices.shape[1] == 3, "vertices must be (V, 3)"),
            (np.isfinite(self.vertices).all(), "vertices contain NaN or infinity"),
            (self.faces.ndim == 2 and self.faces.shape[1] == 3, "faces must be (F, 3) triangles"),
            (self.faces.size > 0 and self.faces.min() >= 0 and self.faces.max() < V, "faces index outside the vertices"),
            (self.joints.shape == (J, 3) and np.isfinite(self.joints).all(), "joints must be finite (J, 3)"),
            (self.parents.shape == (J,) and self.parents[0] == -1, "parents must be (J,) with -1 at the root"),
            (all(0 <= p < i for i, p in enumerate(self.parents[1:], 1)), "every parent must precede its child"),
            (len(self.joint_names) == J, "one joint name per joint"),
            (self.weights.shape == (V, J), f"weights must be (V, J) = ({V}, {J})"),
            (np.isfinite(self.weights).all() and (self.weights >= 0).all(), "weights must be finite and non-negative"),
            (np.allclose(self.weights.sum(1), 1.0, atol=1e-4), "skinning weights must sum to 1 per vertex"),
            (self.smpl_to_body.shape == (3, 3) and np.allclose(self.smpl_to_body @ self.smpl_to_body.T, np.eye(3), atol=1e-5), "smpl_to_body must be a rotation"),
        ]
        if self.shape_directions is not None or self.shape_sd is not None:
            D, sd = self.shape_directions, self.shape_sd
            checks.append((D is not None and sd is not None and D.ndim == 3 and D.shape[1:] == (V, 3)
                           and np.shape(sd) == (D.shape[0],) and 0 < D.shape[0] <= 64,
                           f"shape_directions must be (K, {V}, 3) with K <= 64 and shape_sd (K,)"))
            checks.append((D is not None and sd is not None and np.isfinite(D).all() and np.isfinite(sd).all()
                           and (np.asarray(sd) >= 0).all(), "the shape space must be finite, its sd non-negative"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"{where}: {msg}")

    # ------------------------------------------------------------ posing
    def smpl_pose_to_rotmats(self, pose: np.ndarray) -> np.ndarray:
        """SMPL axis-angle pose(s) to local rotation matrices in the body frame.

        Args:
            pose: (B, 72) or (72,) radians, SMPL frame.
        Returns:
            (B, 24, 3, 3) local rotations in the body frame.
        """
        return smpl_pose_to_rotmats(pose, self.smpl_to_body)

    def pose(self, rotmats: np.ndarray, translation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose the body with local joint rotations (body frame).

        Args:
            rotmats: (B, J, 3, 3) local rotations relative to the rest pose, body frame.
            translation: optional (B, 3) metres, added to every vertex.
        Returns:
            vertices (B, V, 3) metres and joint positions (B, J, 3) metres.
        """
        T = forward_kinematics(self.joints, self.parents, rotmats)
        verts = skin(self.vertices, self.weights, T)
        joints = posed_joint_positions(self.joints, T)
        if translation is not None:
            t = np.asarray(translation, dtype=np.float64)[:, None, :]
            verts = verts + t
            joints = joints + t
        return verts, joints


def smpl_pose_to_rotmats(pose: np.ndarray, smpl_to_body: np.ndarray) -> np.ndarray:
    """(B, 72) or (72,) SMPL axis-angle → (B, 24, 3, 3) rotations in the body frame."""
    p = np.asarray(pose, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.shape[-1] != 72:
        raise InputError(f"SMPL pose must have 72 values per frame, got {p.shape[-1]}")
    R = axis_angle_to_matrix(p.reshape(p.shape[0], 24, 3))
    return change_of_frame(R, smpl_to_body)


def forward_kinematics(joints: np.ndarray, parents: np.ndarray, rotmats: np.ndarray) -> np.ndarray:
    """Skinning transforms of a joint tree whose rest orientations are all the identity (SMPL).

    Args:
        joints: (J, 3) rest joint positions, metres.
        parents: (J,) parent indices, parents precede children, -1 at the root.
        rotmats: (B, J, 3, 3) local rotations, each about its joint, in the body frame.
    Returns:
        (B, J, 4, 4) transforms taking rest-pose points to posed points (rest → posed).
    """
    joints = np.asarray(joints, dtype=np.float64)
    R = np.asarray(rotmats, dtype=np.float64)
    B, J = R.shape[0], R.shape[1]
    if J != joints.shape[0]:
        raise InputError(f"{J} rotations for {joints.shape[0]} joints")
    G = np.zeros((B, J, 4, 4))
    G[..., 3, 3] = 1.0
    for j in range(J):
        p = parents[j]
        # local transform about the joint: x -> R (x - j) + j
        local_t = joints[j] - R[:, j] @ joints[j]
        if p < 0:
            G[:, j, :3, :3] = R[:, j]
            G[:, j, :3, 3] = local_t
        else:
            Gp = G[:, p]
            G[:, j, :3, :3] = Gp[:, :3, :3] @ R[:, j]
            G[:, j, :3, 3] = np.einsum("bik,bk->bi", Gp[:, :3, :3], local_t) + Gp[:, :3, 3]
    return G


def posed_joint_positions(joints: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(J, 3) rest joints and (B, J, 4, 4) transforms → (B, J, 3) posed joint positions."""
    return np.einsum("bjik,jk->bji", transforms[..., :3, :3], joints) + transforms[..., :3, 3]


def blend_transforms(weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(V, J) skinning weights and (B, J, 4, 4) rest → posed joint transforms → (B, V, 3, 4)
    per-vertex blended affine maps (rest → posed; the 3 × 3 part is the vertex's frame)."""
    return np.einsum("vj,bjik->bvik", weights, transforms[..., :3, :])


def skin(vertices: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Linear blend skinning.

    Args:
        vertices: (V, 3) or (B, V, 3) rest vertices, metres (a clothed rest mesh works too).
        weights: (V, J) skinning weights.
        transforms: (B, J, 4, 4) rest → posed joint transforms.
    Returns:
        (B, V, 3) posed vertices, metres.
    """
    v = np.asarray(vertices, dtype=np.float64)
    A = blend_transforms(weights, transforms)  # (B, V, 3, 4)
    if v.ndim == 2:
        return np.einsum("bvik,vk->bvi", A[..., :3], v) + A[..., 3]
    return np.einsum("bvik,bvk->bvi", A[..., :3], v) + A[..., 3]


def pose_features(rotmats: np.ndarray, joints: tuple[int, ...] = CONDITION_JOINTS) -> np.ndarray:
    """CAPE's pose condition: the conditioning joints' local rotations, flattened row-major.

    Args:
        rotmats: (B, 24, 3, 3) local rotations in the bundle's frame.
    Returns:
        (B, 9 * len(joints)) float32 (126 for the 14 CAPE joints).
    """
    R = np.asarray(rotmats)[:, list(joints)]
    return R.reshape(R.shape[0], -1).astype(np.float32)


def smpl_pose(**joints) -> np.ndarray:
    """A 72-d SMPL pose from joint name → axis-angle (SMPL frame, radians); others at rest.
    ``smpl_pose(L_Knee=[1.5, 0, 0])`` folds the left shin backwards."""
    p = np.zeros(72)
    for name, aa in joints.items():
        i = SMPL_JOINT_NAMES.index(name)
        p[3 * i:3 * i + 3] = aa
    return p


def mirror_smpl_pose(pose: np.ndarray) -> np.ndarray:
    """Left/right mirror image of SMPL axis-angle poses (mirror plane x = 0 of the SMPL frame).

    Args:
        pose: (..., 72) radians.
    Returns:
        (..., 72): joints swapped left↔right, axis-angle (x, y, z) → (x, −y, −z).
    """
    p = np.asarray(pose, dtype=np.float64).reshape(pose.shape[:-1] + (24, 3))
    m = p[..., list(SMPL_MIRROR), :].copy()
    m[..., 1:] *= -1.0
    return m.reshape(pose.shape)


def bone_tail(j: int, joints: np.ndarray, parents) -> np.ndarray:
    """(3,) where the bone of joint ``j`` ends: at its child on the body's midline above it
    (the spine), else at its only or first child (limbs); a leaf continues its parent's
    direction by half that bone's length (at least 5 cm). Never shorter than 1 cm."""
    children = [c for c in range(len(joints)) if parents[c] == j]
    head = joints[j]
    if children:
        c = min(children, key=lambda c: (abs(joints[c][0]) > 1e-3, -joints[c][2] + head[2] if abs(joints[c][0]) < 1e-3 else 0))
        tail = joints[c]
    else:
        p = parents[j]
        d = head - joints[p]
        tail = head + d / max(np.linalg.norm(d), 1e-6) * max(0.5 * np.linalg.norm(d), 0.05)
    if np.linalg.norm(tail - head) < 0.01:
        tail = head + np.array([0.0, 0.0, 0.05])
    return tail
