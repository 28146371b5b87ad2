"""Training checkpoints: everything needed to resume a run or export its network."""
from __future__ import annotations

import os

import torch

from .config import config_from_dict
from .nn.model import CAPE, MeshAutoencoder


def save_checkpoint(path: str, state: dict) -> None:
    """Atomic write (temp file + rename): an interrupted save never corrupts the last one."""
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_state(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise ValueError(f"{path} is not a readable checkpoint ({exc})") from exc


def load_checkpoint(path: str, hierarchy):
    """The network of a checkpoint (eval mode: :class:`CAPE`, or :class:`MeshAutoencoder` for a
    baseline run) and its metadata (``provenance``, ``metrics``, ``description``)."""
    st = load_state(path)
    cfg = config_from_dict(st["config"], st.get("config_path", path))
    model = (MeshAutoencoder if st.get("model_kind") == "coma" else CAPE)(hierarchy, cfg.network)
    model.load_state_dict(st["model"])
    return model.eval(), st.get("meta", {})
