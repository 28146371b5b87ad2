"""Blender's Armature modifier (vertex groups, linear blending) on one mesh, in numpy; and the
posed-space Keep Outside that uses it.

Shape keys sit under the Armature modifier: an offset ``d`` written into a key at rest vertex
``x`` ends up at ``A x + t + A d`` once posed, where ``(A | t)`` is the vertex's blend of its
bones' deform matrices. Removing the inward part of ``d`` against the *rest* normal keeps cloth
outside the rest body, but near bending joints ``A`` shears and the posed skin turns, so a
tangential offset can end up inside the posed skin. :meth:`Skin.keep_outside` removes the inward
part in the posed frame instead: with ``n'`` the posed bare mesh's vertex normal and ``u = Aᵀ n'``,
it makes ``d · u ≥ 0``, i.e. ``(A d) · n' ≥ 0``, changing ``d`` only along ``u``.
"""
from __future__ import annotations

import numpy as np

from .geometry import VertexNormals
from .errors import InputError


class Skin:
    """Linear blend skinning of one mesh by an armature, as Blender's Armature modifier computes it
    with vertex groups (no envelopes, no preserve-volume): each vertex blends the deform matrices
    ``pose_matrix · rest_matrix⁻¹`` of its bones, weights normalised to sum 1; a vertex with no
    weight is not moved.

    Args:
        weights: (V, nb) vertex-group weights of the mesh's deforming bones (≥ 0).
        bone_rest: (nb, 4, 4) those bones' rest matrices, armature space (``bone.matrix_local``).
        arm_to_mesh: (4, 4) armature object space → mesh object space.
        rest_vertices: (V, 3) the mesh's rest coordinates, mesh units.
        triangles: (F, 3) its triangles (for the posed normals).
    """

    def __init__(self, weights, bone_rest, arm_to_mesh, rest_vertices, triangles):
        W = np.asarray(weights, dtype=np.float64)
        if W.ndim != 2 or W.shape[0] != len(rest_vertices) or not np.isfinite(W).all():
            raise InputError(f"skin weights must be finite (V, bones) = ({len(rest_vertices)}, n), got {W.shape}")
        W = np.maximum(W, 0.0)
        total = W.sum(1)
        self.moved = total > 0
        W[self.moved] /= total[self.moved, None]
        self.weights = W  # (V, nb), rows sum to 1 (or 0: not moved)
        self._weights_t = np.ascontiguousarray(W.T, dtype=np.float32)
        T = np.asarray(arm_to_mesh, dtype=np.float64)
        self.arm_to_mesh, self.mesh_to_arm = T, np.linalg.inv(T)
        self.rest_inv = np.linalg.inv(np.asarray(bone_rest, dtype=np.float64))
        self.rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
        self._rest_t = np.ascontiguousarray(self.rest_vertices.T, dtype=np.float32)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.normals = VertexNormals(self.triangles, len(self.rest_vertices))

    @property
    def n_bones(self) -> int:
        return len(self.rest_inv)

    def _maps(self, posed: np.ndarray) -> np.ndarray:
        """(B, nb, 4, 4) → (3, 4, B, V) float32: the per-vertex maps, component-major (each
        ``[i, j]`` a contiguous (B, V) array, which keeps the arithmetic below vectorised)."""
        posed = np.asarray(posed, dtype=np.float64)
        D = self.arm_to_mesh @ posed @ self.rest_inv @ self.mesh_to_arm  # (B, nb, 4, 4) mesh space
        B, nb = D.shape[:2]
        Dm = D[:, :, :3, :].transpose(2, 3, 0, 1).reshape(12 * B, nb).astype(np.float32)
        M = (Dm @ self._weights_t).reshape(3, 4, B, -1)  # one product: (12·B, nb) × (nb, V)
        if not self.moved.all():
            M[:, :, :, ~self.moved] = np.eye(3, 4, dtype=np.float32)[:, :, None, None]
        return M

    def _pose(self, M: np.ndarray) -> np.ndarray:
        """(3, 4, B, V) maps → (3, B, V) posed rest vertices."""
        x, y, z = self._rest_t
        return M[:, 0] * x + M[:, 1] * y + M[:, 2] * z + M[:, 3]

    def blend(self, posed: np.ndarray) -> np.ndarray:
        """(B, nb, 4, 4) posed bone matrices (armature space) → (B, V, 3, 4) per-vertex affine
        maps, mesh space (rest mesh coordinates → posed mesh coordinates), float32."""
        return self._maps(posed).transpose(2, 3, 0, 1)

    def pose(self, posed: np.ndarray) -> np.ndarray:
        """(B, nb, 4, 4) posed bone matrices → (B, V, 3) float32 posed bare vertices, mesh units."""
        return self._pose(self._maps(posed)).transpose(1, 2, 0)

    def keep_outside(self, offsets: np.ndarray, posed: np.ndarray, chunk: int = 16) -> np.ndarray:
        """Offsets (B, V, 3) (shape-key displacements of the rest vertices, mesh units) without the
        part that would put them inside the posed skin: ``d − min(d·u, 0) u / |u|²`` with
        ``u = Aᵀ n'`` (see the module docstring). Returns (B, V, 3) float32."""
        offsets = np.asarray(offsets)
        if len(posed) != len(offsets):
            raise InputError(f"{len(offsets)} frames of offsets but {len(posed)} of bone matrices")
        out = np.empty(offsets.shape, np.float32)
        for s in range(0, len(offsets), chunk):
            M = self._maps(posed[s:s + chunk])
            n = self.normals.soa(self._pose(M))  # (3, B, V) posed normals
            u = [M[0, i] * n[0] + M[1, i] * n[1] + M[2, i] * n[2] for i in range(3)]  # Aᵀ n'
            d = offsets[s:s + chunk].transpose(2, 0, 1).astype(np.float32)  # (3, B, V)
            du = d[0] * u[0] + d[1] * u[1] + d[2] * u[2]
            scale = np.minimum(du, 0.0) / np.maximum(u[0] * u[0] + u[1] * u[1] + u[2] * u[2], 1e-12)
            for i in range(3):
                d[i] -= scale * u[i]
            out[s:s + chunk] = d.transpose(1, 2, 0)
        return out
