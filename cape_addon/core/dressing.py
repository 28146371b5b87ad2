"""Dressing a mesh: everything between a Blender scene and the decoder that is not Blender API.

A :class:`Dresser` is built once per target mesh from plain arrays (the mesh's rest vertices and
triangles, the armature's bone rest matrices and the armature → mesh transform). It checks the
mesh against the bundle, works out the similarity that maps mesh coordinates onto the bundle's
body (so mesh data in centimetres, or Y up, works), turns posed bone matrices into the
decoder's pose features and brings decoded offsets back into mesh coordinates.
"""
from __future__ import annotations

import time

import numpy as np

from .body import topology_hash
from .bonemap import required_joints
from .bundle import Bundle
from .pose import bone_deltas, orthonormalize, rest_offsets, similarity_fit, smpl_local_rotations
from .runtime import Decoder
from .geometry import vertex_normals
from .skinning import Skin
from .errors import CapeError

#: the largest displacement scale (Strength) accepted: beyond it the clothing leaves the body
MAX_STRENGTH = 10.0


def fit_strength(decoded: np.ndarray, target: np.ndarray) -> float:
    """The strength s (least squares, in [0, MAX_STRENGTH]) for which s · decoded (V, 3) comes
    closest to the target displacements (V, 3); 1 where nothing was decoded."""
    denom = float((decoded * decoded).sum())
    return float(np.clip((decoded * target).sum() / denom, 0.0, MAX_STRENGTH)) if denom > 0 else 1.0


def check_strength(strength: float) -> float:
    """``strength`` as a float, or DressError where it is not a number in [0, MAX_STRENGTH]."""
    s = float(strength)
    if not (np.isfinite(s) and 0.0 <= s <= MAX_STRENGTH):
        raise DressError(f"strength must be a number from 0 to {MAX_STRENGTH:g}, got {strength!r}")
    return s

#: Longest bake (frames) accepted in one go: 5,000 frames of the default body's offsets are
#: 3.3 GB of shape keys in a .blend file.
MAX_BAKE_FRAMES = 5000
#: Blender's frame limits (MAXFRAME): frames past them cannot be set, so a bake there would
#: key the same pose on every frame
MAX_FRAME = 1048574


class DressError(CapeError):
    """The target cannot be dressed; the message says why and what to do."""


def check_dynamics(amount: float) -> float:
    """``amount`` as a float, or DressError where it is not a number in [0, MAX_DYNAMICS]."""
    from .runtime import check_dynamics as check

    try:
        return check(amount)
    except (TypeError, ValueError) as exc:
        raise DressError(str(exc)) from None


def check_topology(bundle: Bundle, n_vertices: int, triangles: np.ndarray | None) -> None:
    """Raise :class:`DressError` unless the mesh has the bundle body's vertices and triangles.

    Args:
        n_vertices: the mesh's vertex count.
        triangles: (F, 3) its faces, or None when it has faces that are not triangles.
    """
    V = bundle.vertex_count
    if n_vertices != V:
        raise DressError(f"mesh has {n_vertices} vertices, the bundle {bundle.name!r} needs {V} (its body's topology)")
    if triangles is None:
        raise DressError(f"mesh has faces that are not triangles; the bundle {bundle.name!r} needs its body's triangle list")
    if topology_hash(triangles) != bundle.manifest["topology_hash"]:
        raise DressError(f"mesh has {V} vertices but a different triangle list (topology) than the bundle {bundle.name!r}")


def check_bone_map(bone_map: dict[str, str], bone_names: set[str], condition_joints: list[str]) -> None:
    missing = [j for j in required_joints(condition_joints) if not bone_map.get(j)]
    if missing:
        raise DressError(f"bone map incomplete: {', '.join(missing)} not mapped (CAPE panel ▸ Bone Map)")
    absent = [f"{j} → {bone_map[j]}" for j in required_joints(condition_joints) if bone_map[j] not in bone_names]
    if absent:
        raise DressError(f"bone map names bones the armature lacks: {', '.join(absent)}")


class Dresser:
    """Pose features and offsets for one mesh + armature.

    Args:
        bundle: validated bundle.
        rest_vertices: (V, 3) the mesh's rest coordinates (its Basis), mesh data units.
        triangles: (F, 3) or None (non-triangle faces).
        bone_map: SMPL joint name → bone name (Pelvis and the bundle's conditioning joints).
        bone_rest: bone name → (4, 4) rest matrix in armature space (``bone.matrix_local``).
        arm_to_mesh: (4, 4) armature object space → mesh object space
            (``mesh.matrix_world⁻¹ @ armature.matrix_world``).
        threads: onnxruntime threads (0 = default).
        fit: a :class:`cape_addon.core.fit.Fit` for a mesh of another topology than the
            bundle's body (None: the mesh must have the body's topology).
        bone_tails: bone name → (3,) rest tail (armature space), to tell a rig's rest pose
            from the bundle's T-pose where a joint's chain child is not mapped.
        skin: (bone names (nb), weights (V, nb)): the mesh's vertex-group weights of its
            deforming bones. With it, Keep Outside works in the posed frame (see
            :mod:`cape_addon.core.skinning`) and the posed matrices passed around are those of
            :attr:`pose_bones` (the mapped joints' bones first, then the other skin bones).
    """

    def __init__(self, bundle: Bundle, rest_vertices, triangles, bone_map, bone_rest, arm_to_mesh, threads: int = 0,
                 fit=None, bone_tails: dict | None = None, skin: tuple | None = None):
        rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
        if not np.isfinite(rest_vertices).all():
            raise DressError("mesh rest coordinates contain NaN or infinity")
        if fit is None:
            check_topology(bundle, len(rest_vertices), triangles)
        elif len(fit.tri) != len(rest_vertices) or fit.topology_hash != bundle.manifest["topology_hash"]:
            raise DressError("the stored fit belongs to another mesh or bundle: fit the mesh again (CAPE ▸ Model ▸ Fit)")
        check_bone_map(bone_map, set(bone_rest), bundle.condition_joints)
        self.bundle = bundle
        self.fit = fit
        self.rest_vertices = rest_vertices
        self.joints = required_joints(bundle.condition_joints)
        self.bone_map = {j: bone_map[j] for j in self.joints}
        self.bone_rest = np.stack([np.asarray(bone_rest[self.bone_map[j]], dtype=np.float64) for j in self.joints])
        if fit is None:  # mesh coordinates → bundle body: body ≈ s · R · mesh + t
            s, R, _ = similarity_fit(rest_vertices, bundle.body.vertices)
            if not np.isfinite(s) or s <= 0:
                raise DressError("cannot relate the mesh to the bundle body (degenerate rest shape)")
        else:  # the fit's similarity takes the body onto the mesh: mesh ≈ s' R' body + t'
            s, R = 1.0 / fit.info["scale"], np.asarray(fit.info["rotation"]).T
        self.scale, self.mesh_to_bundle = s, R
        self.arm_to_mesh_linear = np.asarray(arm_to_mesh, dtype=np.float64)[:3, :3]
        A = orthonormalize(self.arm_to_mesh_linear)
        self.arm_to_bundle = R @ A
        # a rig whose rest pose is not the bundle's T-pose (an A-pose MakeHuman rig, say)
        body = bundle.body
        heads = {j: self.arm_to_bundle @ self.bone_rest[k][:3, 3] for k, j in enumerate(self.joints)}
        rig = dict(heads)
        from .fit import CHAIN_CHILD

        chain = {j: c for j, c in CHAIN_CHILD.items() if j in heads}
        for j, c in chain.items():
            if c not in rig and bone_tails is not None and bone_map.get(j) in bone_tails:
                rig[c] = self.arm_to_bundle @ np.asarray(bone_tails[bone_map[j]], dtype=np.float64)
        bj = {n: body.joints[i] for i, n in enumerate(body.joint_names)}
        self.rest_offsets = rest_offsets(bj, rig, chain)
        self.decoder = Decoder(bundle, threads=threads)
        self.mesh_normals = (vertex_normals(rest_vertices, np.asarray(triangles)).astype(np.float32)
                             if fit is not None and triangles is not None else None)
        #: bones whose posed matrices :meth:`pose_features` and :meth:`offsets` take, in this order
        self.pose_bones = [self.bone_map[j] for j in self.joints]
        self.skin, self.skin_slots = None, None
        self.timings = {"keep_outside": 0.0}  # seconds spent in the posed-frame Keep Outside, all calls
        if skin is not None and triangles is not None:
            names, weights = skin
            missing = [b for b in names if b not in bone_rest]
            if missing:
                raise DressError(f"skin bones the armature lacks: {', '.join(missing)}")
            self.pose_bones += [b for b in names if b not in self.pose_bones]
            self.skin_slots = np.array([self.pose_bones.index(b) for b in names])
            self.skin = Skin(weights, np.stack([bone_rest[b] for b in names]), arm_to_mesh, rest_vertices, triangles)

    def pose_features(self, posed: np.ndarray) -> np.ndarray:
        """(B, len(pose_bones), 4, 4) posed bone matrices (armature space, order of
        :attr:`pose_bones`; the first ``len(joints)`` are the joints' bones, and those are all
        that is read) → (B, 9·14) decoder pose input."""
        R = self._local_rotations(posed, self.bundle.condition_joints)
        return R.reshape(R.shape[0], -1).astype(np.float32)

    def _local_rotations(self, posed: np.ndarray, joints: list[str]) -> np.ndarray:
        """(B, ≥ len(self.joints), 4, 4) posed matrices → (B, len(joints), 3, 3) local rotations of
        ``joints`` in the bundle frame."""
        posed = np.asarray(posed, dtype=np.float64)[:, :len(self.joints)]
        if not np.isfinite(posed).all():
            raise DressError("armature pose contains NaN or infinity")
        deltas = bone_deltas(self.bone_rest[None], posed)  # (B, J, 3, 3)
        by_joint = {j: deltas[:, k] for k, j in enumerate(self.joints)}
        return smpl_local_rotations(by_joint, joints, self.arm_to_bundle, self.rest_offsets)

    @property
    def motion(self):
        """The bundle's motion input (:class:`cape_addon.core.conditioning.MotionSpec`) or None."""
        return self.bundle.motion

    def body_motion(self, posed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posed matrices of frames in time order → what :func:`condition_sequence` takes.

        Args:
            posed: (T, ≥ len(joints), 4, 4) posed bone matrices (armature space, order of
                :attr:`pose_bones`; the joints' bones are read).
        Returns:
            rotmats (T, 24, 3, 3): the condition joints' local rotations and the Pelvis's
            rotation, bundle frame (the other joints identity); translation (T, 3): the Pelvis
            bone's head relative to its rest position, metres, bundle frame.
        """
        R = self._local_rotations(posed, self.joints)
        posed = np.asarray(posed, dtype=np.float64)
        from .body import SMPL_JOINT_NAMES

        rot = np.tile(np.eye(3), (len(posed), 24, 1, 1))
        rot[:, [SMPL_JOINT_NAMES.index(j) for j in self.joints]] = R
        head = posed[:, 0, :3, 3] - self.bone_rest[0][:3, 3]  # Pelvis first (required_joints)
        trans = self.scale * (head @ (self.mesh_to_bundle @ self.arm_to_mesh_linear).T)
        return rot, trans

    def motion_input(self, posed: np.ndarray, fps: float, frames=None) -> np.ndarray | None:
        """The decoder's motion input (len(frames), size) of the given frames (default all) of
        a posed sequence (:meth:`body_motion`'s ``posed``, frames in time order at ``fps``), or
        None for a pose-only bundle."""
        if self.motion is None:
            return None
        from .conditioning import condition_sequence

        rot, trans = self.body_motion(posed)
        return condition_sequence(self.bundle, rot, trans, fps, frames)["motion"]

    def coordinates(self, z, outfit_one_hot, posed: np.ndarray, strength: float = 1.0, keep_outside: bool = True,
                    progress=None, motion: np.ndarray | None = None, dynamics: float = 1.0,
                    decoder: Decoder | None = None) -> np.ndarray:
        """(B, len(pose_bones), 4, 4) posed bone matrices → (B, V, 3) float32 absolute shape-key
        coordinates (rest + :meth:`offsets`, mesh data units). ``motion``: (B, size) the
        frames' motion input (:meth:`motion_input`), for a bundle with one. ``decoder``: another
        :class:`Decoder` of the same bundle (a worker thread's), else the Dresser's own."""
        off = self.offsets(z, outfit_one_hot, self.pose_features(posed), strength, progress, keep_outside=keep_outside,
                           posed=posed, motion=motion, dynamics=dynamics, decoder=decoder)
        return self.rest_vertices.astype(np.float32)[None] + off

    def offsets(self, z, outfit_one_hot, features, strength: float = 1.0, progress=None,
                keep_outside: bool = True, posed: np.ndarray | None = None, motion: np.ndarray | None = None,
                dynamics: float = 1.0, decoder: Decoder | None = None) -> np.ndarray:
        """Decode and bring into mesh coordinates: (B, V, 3) float32, mesh data units.

        ``keep_outside``: remove the inward part of every displacement against the bundle
        body's rest vertex normal (and, for a fitted mesh, its own), so that no cloth vertex goes
        inside the rest body; with a skin and ``posed`` ((B, len(pose_bones), 4, 4), the frames'
        bone matrices), also against the posed skin (:meth:`Skin.keep_outside`).
        """
        strength = check_strength(strength)
        dynamics = check_dynamics(dynamics)
        d = (decoder or self.decoder).decode(z, features, outfit_one_hot, progress=progress, motion=motion,
                                             dynamics=dynamics)  # bundle frame, metres
        if keep_outside:
            d = clamp_outside(d, self.bundle.body.normals)
        if self.fit is not None:
            out = strength * self.fit.transfer(d, self.bundle.body.faces)
            # again against the mesh's own normals: interpolation and the frame change can tilt
            # a displacement inwards where the two surfaces curve differently
            if keep_outside and self.mesh_normals is not None:
                out = clamp_outside(out, self.mesh_normals)
        else:
            out = (strength / self.scale) * (d @ self.mesh_to_bundle.astype(np.float32))
        if keep_outside and self.skin is not None and posed is not None:
            t = time.perf_counter()
            out = self.skin.keep_outside(out, np.asarray(posed)[:, self.skin_slots])
            self.timings["keep_outside"] += time.perf_counter() - t
        return out

    def to_bundle(self, offsets_mesh: np.ndarray) -> np.ndarray:
        """Mesh-space displacements (B, V, 3) → bundle frame, metres (for the encoder)."""
        if self.fit is not None:
            raise DressError("encoding needs a mesh of the bundle's own topology (this one is dressed through a fit)")
        return self.scale * (np.asarray(offsets_mesh, np.float64) @ self.mesh_to_bundle.T)


def clamp_outside(offsets: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Displacements without their inward normal component.

    Args:
        offsets: (B, V, 3) displacements of the body's rest vertices.
        normals: (V, 3) unit outward vertex normals of the rest body.
    Returns:
        (B, V, 3) float32: ``d − min(d·n, 0) n`` per vertex (tangential part and outward part kept).
    """
    dn = np.einsum("bvk,vk->bv", offsets, normals)
    return (offsets - np.minimum(dn, 0.0)[..., None] * normals[None]).astype(np.float32)


def rest_pose_features(n_joints: int) -> np.ndarray:
    """(1, 9·n_joints) pose input of the rest pose (identity rotations)."""
    return np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (1, n_joints))


def frame_range(start: int, end: int) -> list[int]:
    """Frames of an inclusive range; raises :class:`DressError` for an empty or huge range."""
    if not (-MAX_FRAME <= start <= MAX_FRAME and -MAX_FRAME <= end <= MAX_FRAME):
        raise DressError(f"frame range {start}–{end} leaves Blender's frames ({-MAX_FRAME} to {MAX_FRAME})")
    if end < start:
        raise DressError(f"frame range {start}–{end} is empty (end before start)")
    n = end - start + 1
    if n > MAX_BAKE_FRAMES:
        raise DressError(f"frame range {start}–{end} has {n} frames; at most {MAX_BAKE_FRAMES} per bake (bake in parts)")
    return list(range(start, end + 1))


