"""Pictures of clothed bodies: posing displacements, colouring garments, rendering with
``scripts/render_meshes.py`` in a subprocess (it resets the bpy session)."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SKIN = (0.86, 0.72, 0.62)
CLOTH = (0.25, 0.45, 0.68)  # one garment, or the top
BOTTOM = (0.30, 0.30, 0.34)


def posed(body, disp: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(V, 3) clothed, posed vertices: rest + displacements (V, 3) metres, skinned with the
    local rotations ``rot`` (24, 3, 3) or (216,)."""
    from cape_addon.core.body import forward_kinematics, skin

    T = forward_kinematics(body.joints, body.parents, np.asarray(rot, np.float64).reshape(1, 24, 3, 3))
    return skin(body.vertices[None] + np.asarray(disp, np.float64)[None], body.weights, T)[0]


def garment_colours(disp: np.ndarray, err_mm: np.ndarray | None = None, top_mm: float = 20.0,
                    bottom: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) vertex colours: skin where displacements (V, 3) are under 1 mm, else the cloth
    colour (``bottom`` (V,) bool: those vertices in the bottom garment's), or, with ``err_mm``
    (V,), a white → red ramp of the error up to ``top_mm``."""
    cloth = np.linalg.norm(disp, axis=-1) > 1e-3
    out = np.tile(np.array(SKIN), (len(disp), 1))
    if err_mm is None:
        out[cloth] = CLOTH
        if bottom is not None:
            out[cloth & bottom] = BOTTOM
    else:
        t = np.clip(err_mm / top_mm, 0, 1)[cloth, None]
        out[cloth] = (1 - t) * np.array([0.92, 0.92, 0.95]) + t * np.array([0.85, 0.1, 0.1])
    return out


def render_coloured(meshes, colours, labels, out_png: str, rows: int, size, view: str = "front") -> None:
    """Render same-topology meshes [(V (n, 3), F)] with vertex colours [(n, 3)] to ``out_png``."""
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "m.npz")
        np.savez(npz, faces=meshes[0][1], vertices=np.stack([m[0] for m in meshes]), labels=np.array(labels),
                 vertex_colors=np.stack(colours), colors=np.tile(SKIN, (len(meshes), 1)))
        os.makedirs(os.path.dirname(os.path.abspath(out_png)), exist_ok=True)
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "render_meshes.py"), npz, out_png, "--rows", str(rows),
                        "--size", f"{size[0]}x{size[1]}", "--view", view, "--gap", "0.15"], check=True, capture_output=True)
