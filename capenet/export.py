"""Export a CAPE network's decoder and encoder to ONNX and write a model bundle.

``python -m capenet.export --checkpoint CKPT --out models/NAME`` (a trained run), or
``--untrained`` for a randomly initialised network (placeholder bundle, said in its manifest).
"""
from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import warnings

import torch
from torch import nn

from cape_addon.core.body import CONDITION_JOINT_NAMES, Body
from cape_addon.core.bundle import FORMAT, FORMAT_VERSION, load_bundle, write_manifest

from .nn.graph import export_mode
from .nn.model import CAPE, CapeConfig

OPSET = 17
# the TorchScript exporter (dynamo=False) needs no onnxscript; its deprecation notice is expected
warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export", category=DeprecationWarning)
OUTFITS = ["shortlong", "shortshort", "longshort", "longlong"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _DecoderExport(nn.Module):
    def __init__(self, decoder):
        super().__init__()
        self.decoder = decoder

    def forward(self, z, pose, outfit):
        return self.decoder(z, pose, outfit)


class _EncoderExport(nn.Module):
    def __init__(self, encoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, offsets):
        return self.encoder(offsets)


#: the largest distance (mm) a vertex of an exported decoder may be from the PyTorch network's
PARITY_MM = 0.05


def export_decoder(model: CAPE, path: str) -> dict:
    """Write ``decoder.onnx``: z (B, nz), pose (B, 126), outfit (B, n) → offsets (B, V, 3).

    The conditioned CAPE decoder is written as the hand-built graph of
    :mod:`capenet.onnx_decoder` (faster in onnxruntime than the traced one: docs/performance.md)
    and checked against the PyTorch network: at most :data:`PARITY_MM` on every vertex. Should
    that check fail, the traced graph is written instead, with a warning and the reason in the
    returned record (a bundle export never stops on it). An unconditioned decoder (the
    CoMA-style baseline) is traced. Returns what the manifest records about the decoder."""
    if not getattr(model.decoder, "conditioned", False):
        export_decoder_traced(model, path)
        return {"decoder_graph": "traced", "decoder_opset": OPSET}
    from .onnx_decoder import OPSET as FAST_OPSET
    from .onnx_decoder import export_decoder_fast, max_deviation_mm

    try:
        export_decoder_fast(model, path)
        dev = max_deviation_mm(model.decoder, path)
        why = f"{dev:.3g} mm from the PyTorch network, at most {PARITY_MM} mm allowed"
    except Exception as exc:  # noqa: BLE001 - reported, and the traced export ships instead
        dev, why = float("inf"), f"{exc.__class__.__name__}: {exc}"
    if dev <= PARITY_MM:
        return {"decoder_graph": "capenet.onnx_decoder", "decoder_opset": FAST_OPSET, "decoder_parity_mm": dev}
    warnings.warn(f"the hand-built decoder graph failed its check ({why}); exporting the traced decoder instead")
    export_decoder_traced(model, path)
    return {"decoder_graph": "traced", "decoder_opset": OPSET, "decoder_fast_failed": why}


def export_decoder_traced(model: CAPE, path: str) -> None:
    """The decoder traced from its PyTorch code by the TorchScript exporter (opset 17): the
    export of the bundles before 2026-12-16, kept as the bench's reference and for the
    unconditioned baseline."""
    cfg = model.cfg
    args = (torch.zeros(2, cfg.nz), torch.zeros(2, cfg.pose_dim), torch.zeros(2, cfg.n_outfits))
    with torch.no_grad(), export_mode(model):
        torch.onnx.export(
            _DecoderExport(model.decoder).eval(), args, path, input_names=["z", "pose", "outfit"],
            output_names=["offsets"], opset_version=OPSET, dynamo=False,
            dynamic_axes={"z": {0: "batch"}, "pose": {0: "batch"}, "outfit": {0: "batch"}, "offsets": {0: "batch"}},
        )


def export_encoder(model: CAPE, path: str) -> None:
    """Write ``encoder.onnx``: offsets (B, V, 3) → mean, logvar (B, nz)."""
    V = model.graph.sizes[0]
    with torch.no_grad(), export_mode(model):
        torch.onnx.export(
            _EncoderExport(model.encoder).eval(), (torch.zeros(2, V, 3),), path, input_names=["offsets"],
            output_names=["mean", "logvar"], opset_version=OPSET, dynamo=False,
            dynamic_axes={"offsets": {0: "batch"}, "mean": {0: "batch"}, "logvar": {0: "batch"}},
        )


def git_revision() -> str:
    """HEAD's short hash, ``+dirty`` when code or configs differ from it (bundles under models/,
    which an export rewrites, do not count)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!models"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


ATTRIBUTION = """\
# Attribution

The body asset `{body}` in this bundle is derived from the `anny` parametric body model
(NAVER Corp.; code Apache-2.0, MakeHuman-derived assets CC0 1.0): its default phenotype and
topology, re-posed to a T-pose, with an SMPL-style 24-joint skeleton placed on it and anny's
rig weights merged onto those joints. No SMPL data, template or code is contained.

The networks (`decoder.onnx`, `encoder.onnx`) implement the architecture of
"Learning to Dress 3D People in Generative Clothing" (Ma et al., CVPR 2020), written anew for
this project; they contain no weights of CAPE's public release. Licence of this bundle: {licence}.
"""


def write_bundle(model: CAPE, body: Body, out_dir: str, name: str, *, outfits=OUTFITS, trained: bool,
                 provenance: dict, metrics: dict, licence: str = "Apache-2.0", description: str = "") -> str:
    """Export ``model`` with ``body`` into the bundle folder ``out_dir`` and validate it.

    The bundle is assembled in a temporary folder next to ``out_dir`` and moved into place only
    once it validates, so a failed export never leaves a half-written bundle.
    """
    if model.graph.sizes[0] != body.n_vertices:
        raise ValueError(f"network has {model.graph.sizes[0]} vertices, body {body.n_vertices}")
    if len(outfits) != model.cfg.n_outfits:
        raise ValueError(f"{len(outfits)} outfit names for a network with {model.cfg.n_outfits} outfits")
    from cape_addon.core.atomic import replaced

    os.makedirs(os.path.dirname(os.path.abspath(out_dir)), exist_ok=True)
    with replaced(out_dir, "bundle") as tmp:
        os.makedirs(tmp)
        model = model.eval()
        dec_info = export_decoder(model, os.path.join(tmp, "decoder.onnx"))
        export_encoder(model, os.path.join(tmp, "encoder.onnx"))
        body.save(os.path.join(tmp, "body.npz"))
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "description": description,
            "licence": licence,
            "trained": trained,
            "vertex_count": body.n_vertices,
            "topology_hash": body.topology_hash,
            "body": "body.npz",
            "decoder": "decoder.onnx",
            "encoder": "encoder.onnx",
            "latent_size": model.cfg.nz,
            "outfits": list(outfits),
            "condition_joints": list(CONDITION_JOINT_NAMES),
            "pose_encoding": "local rotation matrices of condition_joints, row-major, bundle frame",
            "units": "metres",
            "up_axis": "Z",
            "forward_axis": "-Y",
            "network": model.cfg.to_dict(),
            "onnx": {"opset": OPSET, "decoder_inputs": ["z", "pose", "outfit"], "decoder_outputs": ["offsets"],
                     "encoder_inputs": ["offsets"], "encoder_outputs": ["mean", "logvar"], **dec_info},
            "provenance": {"code_revision": git_revision(), "exported": datetime.date.today().isoformat(), **provenance},
            "metrics": metrics,
        }
        write_manifest(tmp, manifest)
        with open(os.path.join(tmp, "ATTRIBUTION.md"), "w", encoding="utf-8") as fh:
            fh.write(ATTRIBUTION.format(body="body.npz", licence=licence))
        load_bundle(tmp)  # refuse to publish a bundle the add-on would reject
    return out_dir


def untrained_model(hierarchy, cfg: CapeConfig) -> CAPE:
    """A randomly initialised network whose offsets are of clothing size (centimetres, not the
    metre-sized output of a fresh initialisation): the output layer is scaled by 1/20."""
    model = CAPE(hierarchy, cfg)
    with torch.no_grad():
        model.decoder.out_conv.lin.weight.mul_(0.05)
    return model.eval()


def body_hierarchy(body: Body, n_down: int = 4):
    """The mesh hierarchy of a body's topology, built once and cached under ``.cache/hierarchy``."""
    from .mesh import cached_hierarchy

    return cached_hierarchy(body.vertices, body.faces, os.path.join(ROOT, ".cache", "hierarchy"), n_down=n_down)


def config_rationale(path: str) -> str:
    """The leading comment block of a training config (why it departs from the paper), as one
    paragraph; empty when the file is gone."""
    if not os.path.isfile(path):
        return ""
    lines = []
    for line in open(path, encoding="utf-8"):
        if not line.startswith("#"):
            break
        lines.append(line[1:].strip())
    return " ".join(l for l in lines if l)


def main(argv=None) -> int:
    from .config import load_config

    ap = argparse.ArgumentParser(description="export a CAPE network to a model bundle")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="training checkpoint (.pt)")
    src.add_argument("--weights", help="network weights kept by --save-weights (models/weights/*.npz), instead of a checkpoint")
    src.add_argument("--untrained", action="store_true", help="randomly initialised network (placeholder bundle)")
    ap.add_argument("--save-weights", help="with --checkpoint: also keep the network weights in this npz (no pickle)")
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "default.toml"))
    ap.add_argument("--body", default=os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
    ap.add_argument("--out", required=True, help="bundle folder to (re)write")
    ap.add_argument("--name", default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    body = Body.load(a.body)
    name = a.name or os.path.basename(os.path.normpath(a.out))
    if a.untrained:
        cfg = load_config(a.config)
        torch.manual_seed(a.seed)
        model = untrained_model(body_hierarchy(body), cfg.network)
        write_bundle(model, body, a.out, name, trained=False,
                     provenance={"data": "none", "training": f"untrained: random initialisation, seed {a.seed}", "config": os.path.relpath(a.config, ROOT)},
                     metrics={}, description="Placeholder: an UNTRAINED network with the bundle format of a real one, "
                     "so that the extension can be built and tested. Its clothing is noise.")
    else:
        from .checkpoint import load_checkpoint, load_state, load_weights, save_weights

        if a.weights:
            model, meta = load_weights(a.weights)
            if model.graph.sizes[0] != body.n_vertices:
                raise SystemExit(f"{a.weights}: a network for {model.graph.sizes[0]} vertices, {a.body} has {body.n_vertices}")
        else:
            hier = body_hierarchy(body)
            model, meta = load_checkpoint(a.checkpoint, hier)
            if a.save_weights:
                os.makedirs(os.path.dirname(os.path.abspath(a.save_weights)), exist_ok=True)
                save_weights(a.save_weights, model, hier, load_state(a.checkpoint)["config"], meta)
                print(f"kept the network weights in {a.save_weights}")
        prov = meta.get("provenance", {})
        cfg_file = os.path.join(ROOT, prov.get("training", {}).get("config", ""))
        write_bundle(model, body, a.out, name, trained=True, provenance=prov,
                     metrics=meta.get("metrics", {}), description=meta.get("description") or config_rationale(cfg_file))
    print(f"wrote bundle {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
