"""Render the default body at rest and in a few SMPL poses to a PNG (docs picture).

    python scripts/render_body.py OUT.png [--body models/bodies/anny_default.npz]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from cape_addon.core.body import Body, smpl_pose  # noqa: E402



POSES = {
    "rest (T-pose)": smpl_pose(),
    "arm raise": smpl_pose(L_Shoulder=[0, 0, 1.0], R_Shoulder=[0, 0, 1.2], R_Elbow=[0, 1.2, 0]),
    "knee bend": smpl_pose(L_Hip=[-1.2, 0, 0.1], L_Knee=[1.8, 0, 0], R_Shoulder=[0, 0, 1.1], L_Shoulder=[0, 0, -1.1]),
    "twist": smpl_pose(Spine1=[0, 0.35, 0], Spine2=[0.1, 0.3, 0], Spine3=[0.1, 0.3, 0], Neck=[0, -0.5, 0],
                       L_Shoulder=[0, 0.3, -1.2], R_Shoulder=[0, -0.3, 1.2]),
}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--body", default=os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
    a = ap.parse_args()
    body = Body.load(a.body)
    V, _ = body.pose(body.smpl_pose_to_rotmats(np.stack(list(POSES.values()))))
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "meshes.npz")
        np.savez(npz, faces=body.faces, vertices=V, labels=np.array(list(POSES)))
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "render_meshes.py"), npz, a.out, "--size", "2000x700"], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
