"""Training curves: ``loss.png`` of a run folder from its ``metrics.jsonl`` (the generator's
reconstruction losses, KL and adversarial losses, the validation error)."""
from __future__ import annotations

import json
import os

import numpy as np


def plot_curves(run_dir: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(l) for l in open(os.path.join(run_dir, "metrics.jsonl"))]
    tr = [r for r in rows if r["kind"] == "train"]
    va = [r for r in rows if r["kind"] == "val"]
    if not tr:
        return
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    x = [r["epoch"] for r in tr]
    for k in ("recon", "edge", "fold"):
        if k in tr[0]:  # fold: only runs that weigh the fold loss log it
            ax[0].plot(x, [r[k] * 1000 for r in tr], label=f"{k} (mm)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("epoch")
    ax[0].legend()
    ax[0].set_title("generator reconstruction losses")
    ax[1].plot(x, [r["kl"] for r in tr], label="KL")
    if "gan_g" in tr[0]:
        ax[1].plot(x, [r["gan_g"] for r in tr], label="GAN (G)")
        ax[1].plot(x, [r["gan_d"] for r in tr], label="GAN (D)")
    if "adv_c" in tr[0]:
        ax[1].plot(x, [r["adv_c"] for r in tr], label="outfit from z (classifier CE)")
        ax[1].axhline(np.log(4), color="grey", lw=0.5)
    ax[1].set_xlabel("epoch")
    ax[1].legend()
    ax[1].set_title("KL and adversarial losses")
    if va:
        ax[2].plot([r["epoch"] for r in va], [r["ae_mean_mm"] for r in va], "o-", label="val per-vertex error, all (mm)")
        if "ae_clothing_mm" in va[0]:
            ax[2].plot([r["epoch"] for r in va], [r["ae_clothing_mm"] for r in va], "o-", label="val, clothing vertices (mm)")
        ax[2].set_xlabel("epoch")
        ax[2].legend()
        ax[2].set_title("validation auto-encoding error")
    fig.tight_layout()
    fig.savefig(os.path.join(run_dir, "loss.png"), dpi=90)
    plt.close(fig)
