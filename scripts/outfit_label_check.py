"""How far the shipped bundle's outfit label decides which garments appear, against the latent
code: decodes test poses with z = 0 and with z ~ N(0, I) for each outfit, and reports the mean
displacement (mm) on the vertices only long trousers cover (lower legs) and only long sleeves
cover (forearms), next to the ground truth of each outfit.

    python scripts/outfit_label_check.py [--bundle models/cape-anny-default] [--data data/synthetic]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cape_addon.core.body import SMPL_JOINT_NAMES  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--data", default=os.path.join(ROOT, "data", "synthetic"))
    ap.add_argument("--frames", type=int, default=64)
    a = ap.parse_args()
    m = json.load(open(os.path.join(a.bundle, "bundle.json")))
    sess = ort.InferenceSession(os.path.join(a.bundle, m["decoder"]), providers=["CPUExecutionProvider"])
    rot = np.load(os.path.join(a.data, "test_rot.npy"), mmap_mode="r")  # (N, 216) local rotations
    disp = np.load(os.path.join(a.data, "test_disp.npy"), mmap_mode="r")  # (N, V, 3) metres
    lab = np.load(os.path.join(a.data, "test_clo_label.npy"))  # (N, 4) one-hot
    idx = [SMPL_JOINT_NAMES.index(j) for j in m["condition_joints"]]
    names = m["outfits"]
    gt = {n: np.linalg.norm(disp[np.where(lab[:, k] == 1)[0][:200]], axis=-1) * 1000 for k, n in enumerate(names)}
    cov = {n: (g > 1.0).mean(0) > 0.5 for n, g in gt.items()}
    regions = {"lower legs": cov["shortlong"] & ~cov["shortshort"], "forearms": cov["longshort"] & ~cov["shortshort"]}
    n = a.frames
    pose = np.asarray(rot[:n]).reshape(n, 24, 9)[:, idx].reshape(n, -1).astype(np.float32)
    zs = {"z = 0": np.zeros((n, m["latent_size"]), np.float32),
          "z ~ N(0, I)": np.random.default_rng(0).standard_normal((n, m["latent_size"])).astype(np.float32)}
    print(f"{a.bundle}: {n} test poses; regions: " + ", ".join(f"{k} {v.sum()} vertices" for k, v in regions.items()))
    print(f"{'':14s}{'outfit':12s}" + "".join(f"{k + ' mm':>16s}{'> 2 mm':>9s}" for k in regions))
    for zk, z in zs.items():
        for k, name in enumerate(names):
            o = np.zeros((n, len(names)), np.float32)
            o[:, k] = 1
            d = np.linalg.norm(sess.run(None, {"z": z, "pose": pose, "outfit": o})[0], axis=-1) * 1000
            print(f"{zk:14s}{name:12s}" + "".join(f"{d[:, r].mean():16.1f}{(d[:, r] > 2).mean():9.0%}" for r in regions.values()))
    for name, g in gt.items():
        print(f"{'ground truth':14s}{name:12s}" + "".join(f"{g[:, r].mean():16.1f}{(g[:, r] > 2).mean():9.0%}" for r in regions.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
