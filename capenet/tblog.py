"""Training curves as TensorBoard event files (``python -m capenet.train ... --tensorboard DIR``).

Only rank 0 writes (under torchrun), and nothing is written without a folder. ``tensorboard`` is
a training dependency (requirements.txt), never the add-on's. A resumed run drops what a stopped
run had logged after its last checkpoint (``purge_step``), so the curves never fold back.
"""
from __future__ import annotations

import numpy as np


class TensorBoard:
    """Scalars and pictures of one run, in ``folder``, from ``start_step`` on."""

    def __init__(self, folder: str, start_step: int = 0):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:  # tensorboard not installed
            raise SystemExit(f"--tensorboard needs the tensorboard package (pip install -r requirements.txt): {exc}") from None
        self.writer = SummaryWriter(folder, purge_step=start_step or None)

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        for k, v in values.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                self.writer.add_scalar(f"{prefix}/{k}", float(v), step)
        self.writer.flush()

    def image(self, tag: str, rgb: np.ndarray, step: int) -> None:
        """``rgb``: (H, W, 3) uint8."""
        self.writer.add_image(tag, rgb, step, dataformats="HWC")
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def decoded_frames_picture(rest: np.ndarray, truth: np.ndarray, decoded: np.ndarray, up: int = 2, side: int = 0) -> np.ndarray:
    """(H, W, 3) uint8: for each frame, the clothed body in the rest pose (rest + displacements,
    seen from the front) as the data has it (top row) and as decoded (bottom row), vertices
    coloured by their displacement (white 0 → red ≥ 20 mm).

    Args:
        rest: (V, 3) the body's rest vertices (metres).
        truth, decoded: (B, V, 3) displacements (metres).
        up, side: the body frame's up axis and the horizontal axis seen from the front.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    B = len(truth)
    fig, axes = plt.subplots(2, B, figsize=(2.2 * B, 4.6), squeeze=False)
    for row, (name, D) in enumerate((("data", truth), ("decoded", decoded))):
        for j in range(B):
            ax = axes[row, j]
            P = rest + D[j]
            mag = np.clip(np.linalg.norm(D[j], axis=-1) / 0.02, 0, 1)
            ax.scatter(P[:, side], P[:, up], s=0.2, c=np.stack([np.ones_like(mag), 1 - mag, 1 - mag], 1), linewidths=0)
            ax.set_aspect("equal")
            ax.axis("off")
            ax.set_title(f"{name} {j}", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb
