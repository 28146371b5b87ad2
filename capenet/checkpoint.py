"""Training checkpoints: everything needed to resume a run or export its network."""
from __future__ import annotations

import os

import torch

from .config import config_from_dict
from .nn.model import CAPE, MeshAutoencoder


def save_checkpoint(path: str, state: dict) -> None:
    """Atomic write (temp file + rename): an interrupted save never corrupts the last one."""
    from cape_addon.core.atomic import replaced

    with replaced(path, "checkpoint") as tmp:
        torch.save(state, tmp)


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


#: where ``make bundle`` keeps the shipped model's network weights (outside the bundle, so the
#: extension zip does not carry them): enough to re-export the bundle without a training run
WEIGHT_PREFIXES = ("encoder.", "decoder.")


def save_weights(path: str, model, hierarchy, config: dict, meta: dict) -> None:
    """The encoder's and decoder's parameters and buffers (not the discriminator, the latent
    classifier or the shared mesh graph), the mesh hierarchy they were trained on (QEM
    decimation need not give the same hierarchy on another CPU) and the config and metadata as
    JSON, in one npz without pickle (:func:`cape_addon.core.npzio.save_npz`: deterministic, atomic)."""
    import json

    import numpy as np

    from cape_addon.core.npzio import save_npz

    arrays = {f"param/{k}": v.detach().cpu().numpy() for k, v in model.state_dict().items()
              if k.startswith(WEIGHT_PREFIXES) and ".graph." not in k}
    arrays.update({f"hierarchy/{k}": np.asarray(v) for k, v in hierarchy.to_arrays().items()})
    arrays["config.json"] = np.array([json.dumps(config, sort_keys=True)])
    arrays["meta.json"] = np.array([json.dumps(meta, sort_keys=True, default=str)])
    arrays["model_kind"] = np.array(["cape"])
    save_npz(path, arrays)


def read_weights(path: str):
    """(CAPE in eval mode with the stored encoder and decoder, state) from :func:`save_weights`'
    file, the state as a checkpoint holds it: ``config`` (dict), ``meta``, ``config_path``; the
    discriminator and classifier are left at their initialisation (unused by export)."""
    import json

    from cape_addon.core.npzio import load_npz

    from .mesh import MeshHierarchy

    try:
        d = load_npz(path)
    except Exception as exc:
        raise ValueError(f"{path} is not a readable weights file ({exc})") from exc
    hier = MeshHierarchy.from_arrays({k[len("hierarchy/"):]: v for k, v in d.items() if k.startswith("hierarchy/")})
    config = json.loads(str(d["config.json"][0]))
    model = CAPE(hier, config_from_dict(config, path).network)
    params = {k[len("param/"):]: torch.from_numpy(v) for k, v in d.items() if k.startswith("param/")}
    missing = [k for k in model.state_dict() if k.startswith(WEIGHT_PREFIXES) and ".graph." not in k and k not in params]
    if missing:
        raise ValueError(f"{path} lacks {len(missing)} weights (e.g. {missing[0]})")
    model.load_state_dict(params, strict=False)
    return model.eval(), {"config": config, "meta": json.loads(str(d["meta.json"][0])), "config_path": path}


def load_weights(path: str):
    """(CAPE in eval mode, meta) of :func:`read_weights`."""
    model, state = read_weights(path)
    return model, state["meta"]


def check_network_body(model, body, source: str, body_name: str) -> None:
    """Stop (SystemExit, naming ``source`` and ``body_name``) unless ``model`` is a network for
    ``body``'s vertex count."""
    if model.graph.sizes[0] != body.n_vertices:
        raise SystemExit(f"{source}: a network for {model.graph.sizes[0]} vertices, {body_name} has {body.n_vertices}")
