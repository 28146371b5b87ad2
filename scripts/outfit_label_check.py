"""How far the shipped bundle's outfit label decides which garments appear, against the latent
code: decodes test poses with z = 0 and with z ~ N(0, I) for each outfit, and reports the mean
displacement (mm) on the vertices only long trousers cover (lower legs) and only long sleeves
cover (forearms), next to the ground truth of each outfit.

    python scripts/outfit_label_check.py [--bundle models/cape-anny-default] [--data data/synthetic]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cape_addon.core.body import pose_features  # noqa: E402
from cape_addon.core.bundle import load_bundle  # noqa: E402
from cape_addon.core.runtime import Decoder, outfit_one_hot  # noqa: E402
from capenet.data.layout import read_dataset  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--data", default=os.path.join(ROOT, "data", "synthetic"))
    ap.add_argument("--frames", type=int, default=64)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    dec = Decoder(bundle)
    test = read_dataset(a.data, "test")
    names = bundle.outfits
    label = np.asarray(test.clo_label).argmax(1)
    gt = {name: np.linalg.norm(test.disp[np.flatnonzero(label == k)[:200]], axis=-1) * 1000 for k, name in enumerate(names)}
    cov = {name: (g > 1.0).mean(0) > 0.5 for name, g in gt.items()}
    regions = {"lower legs": cov["shortlong"] & ~cov["shortshort"], "forearms": cov["longshort"] & ~cov["shortshort"]}
    n = a.frames
    pose = pose_features(np.asarray(test.rot[:n]).reshape(n, 24, 3, 3))
    zs = {"z = 0": np.zeros((n, bundle.latent_size), np.float32),
          "z ~ N(0, I)": np.random.default_rng(0).standard_normal((n, bundle.latent_size)).astype(np.float32)}
    print(f"{a.bundle}: {n} test poses; regions: " + ", ".join(f"{k} {v.sum()} vertices" for k, v in regions.items()))
    print(f"{'':14s}{'outfit':12s}" + "".join(f"{k + ' mm':>16s}{'> 2 mm':>9s}" for k in regions))

    def row(label_: str, name: str, d_mm: np.ndarray) -> None:
        print(f"{label_:14s}{name:12s}" + "".join(f"{d_mm[:, r].mean():16.1f}{(d_mm[:, r] > 2).mean():9.0%}" for r in regions.values()))

    for zk, z in zs.items():
        for name in names:
            row(zk, name, np.linalg.norm(dec.decode(z, pose, outfit_one_hot(bundle, name, n)), axis=-1) * 1000)
    for name, g in gt.items():
        row("ground truth", name, g)
    return 0


if __name__ == "__main__":
    sys.exit(main())
