"""Export a CAPE network's decoder and encoder to ONNX and write a model bundle.

``python -m capenet.export --checkpoint CKPT --out models/NAME`` (a trained run), or
``--untrained`` for a randomly initialised network (placeholder bundle, said in its manifest).
"""
from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import subprocess
import sys
import warnings

import numpy as np
import torch
from torch import nn

from cape_addon.core.body import CONDITION_JOINT_NAMES, SMPL_TO_ZUP, Body
from cape_addon.core.bundle import FORMAT, FORMAT_VERSION, OPEN_LICENCES, load_bundle, write_manifest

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

    def forward(self, z, pose, outfit, motion=None, dynamics=None):
        if motion is not None:  # a motion decoder takes [pose | motion | dynamics] as one input
            pose = torch.cat([pose, motion, dynamics], dim=1)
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
    names = decoder_inputs(model)
    if len(names) > 3:
        args += (torch.zeros(2, cfg.motion_size), torch.ones(2, 1))
    with torch.no_grad(), export_mode(model):
        torch.onnx.export(
            _DecoderExport(model.decoder).eval(), args, path, input_names=names,
            output_names=["offsets"], opset_version=OPSET, dynamo=False,
            dynamic_axes={**{n: {0: "batch"} for n in names}, "offsets": {0: "batch"}},
        )


def decoder_inputs(model) -> list[str]:
    """The exported decoder's input names: z, pose, outfit, and for a motion decoder motion and
    dynamics."""
    dyn = getattr(model.decoder, "dynamic", None) is not None
    return ["z", "pose", "outfit"] + (["motion", "dynamics"] if dyn else [])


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
rig weights merged onto those joints, and a linear shape space made from other anny phenotypes
(the fit's first step onto a user's mesh). No SMPL data, template or code is contained.

The networks (`decoder.onnx`, `encoder.onnx`) implement the architecture of
"Learning to Dress 3D People in Generative Clothing" (Ma et al., CVPR 2020), written anew for
this project; they contain no weights of CAPE's public release. Licence of this bundle: {licence}.
"""

#: the licence of a bundle on the project's open body, trained on open data (Apache-2.0)
OPEN_LICENCE = OPEN_LICENCES[0]
#: the project's open body (derived from anny): a bundle whose body has its topology may be shared
OPEN_BODY = os.path.join(ROOT, "models", "bodies", "anny_default.npz")
CAPE_LICENCE_URL = "https://cape.is.tue.mpg.de/license.html"
SMPL_LICENCE_URL = "https://smpl.is.tue.mpg.de/modellicense.html"
#: the licence of a bundle trained on the CAPE dataset (whose body is then the user's SMPL mesh)
CAPE_LICENCE = (
    "Non-commercial scientific research only; not redistributable. Trained on the CAPE dataset (CAPE "
    "licence of the Max Planck Institute for Intelligent Systems) with the SMPL body model, whose mesh is its "
    "body (SMPL model licence); every user must hold both licences. See ATTRIBUTION.md.")
#: the licence of a bundle whose body is the user's SMPL mesh (a CAPE conversion's body.npz), not
#: trained on the CAPE dataset
SMPL_LICENCE = (
    "Non-commercial scientific research only; not redistributable. Its body is the SMPL body model's mesh "
    "(SMPL model licence of the Max Planck Society); every user must hold that licence. See ATTRIBUTION.md.")
#: the licence of a bundle whose body is neither the open body nor a converted CAPE dataset's
UNKNOWN_LICENCE = (
    "Unknown, so not redistributable: the body asset is not the project's open anny body and its origin is not "
    "recorded. See ATTRIBUTION.md.")

ATTRIBUTION_SMPL = """\
# Attribution and licence: NOT redistributable

Licence of this bundle: {licence}

Non-commercial scientific research only. Do not share this bundle, publish it, commit it or
package it in an extension (`make extension` refuses it). Everyone who uses it must hold the
licences below.

- The body asset `{body}` ({vertices} vertices) is the SMPL body model of whoever exported this
  bundle, as `capenet.data.cape` converts it ({body_source}): SMPL's topology and skinning
  weights, SMPL's kinematic tree, joints regressed with SMPL's joint regressor. SMPL (Loper et
  al., SIGGRAPH Asia 2015) is licensed by the Max Planck Society for non-commercial scientific
  research only and may not be redistributed: {smpl_url}
- The networks (`decoder.onnx`, `encoder.onnx`) implement the architecture of "Learning to Dress
  3D People in Generative Clothing" (Ma et al., CVPR 2020), written anew for this project; they
  contain no weights of CAPE's public release. {networks}

Nothing of the project's open anny body is in this bundle.
"""
_TRAINED_ON_CAPE = """They were trained on the CAPE dataset (the conversion
  {data}), licensed by the Max Planck Institute for Intelligent Systems for non-commercial
  scientific research only, not to be redistributed: {cape_url}. Their weights derive from it."""
_NOT_TRAINED_ON_CAPE = "They were not trained on the CAPE dataset: the SMPL body alone restricts this bundle."

ATTRIBUTION_UNKNOWN = """\
# Attribution and licence: not redistributable

Licence of this bundle: {licence}

The body asset `{body}` ({vertices} vertices) is not the project's open body
(`models/bodies/anny_default.npz`, derived from anny) and the export did not record where it
comes from. Until its licence is known, keep the bundle to yourself (`make extension` refuses it).

The networks (`decoder.onnx`, `encoder.onnx`) implement the architecture of
"Learning to Dress 3D People in Generative Clothing" (Ma et al., CVPR 2020), written anew for
this project; they contain no weights of CAPE's public release.
"""


def _open_topology() -> str | None:
    """The topology hash of the project's open body (None where its file is missing)."""
    try:
        return _topology_of(OPEN_BODY, os.stat(OPEN_BODY).st_mtime_ns)
    except (OSError, ValueError, KeyError):
        return None


@functools.lru_cache(maxsize=4)
def _topology_of(path: str, mtime_ns: int) -> str:
    from cape_addon.core.body import topology_hash
    from cape_addon.core.npzio import load_npz

    return topology_hash(load_npz(path)["faces"])


def cape_conversion_of(body_path: str | None) -> str | None:
    """The CAPE conversion folder a body asset was read from (``meta.json`` beside it says
    ``"source": "cape"``: :mod:`capenet.data.cape.convert` builds that ``body.npz`` from the
    user's SMPL model), or None."""
    if not body_path:
        return None
    folder = os.path.dirname(body_path) or "."
    try:
        with open(os.path.join(folder, "meta.json"), encoding="utf-8") as fh:
            meta = json.load(fh)
    except (OSError, ValueError):
        return None
    return folder if isinstance(meta, dict) and meta.get("source") == "cape" else None


def bundle_licence(body: Body, provenance: dict, body_path: str | None = None) -> dict:
    """The licence of a bundle of ``body`` with this provenance, decided, not chosen:
    ``{"licence", "redistributable", "attribution"}`` (the text of ``ATTRIBUTION.md``).

    * trained on a converted CAPE release (the checkpoint's ``provenance.data.source`` is
      ``"cape"``; its body is then the user's SMPL mesh): :data:`CAPE_LICENCE`, not redistributable;
    * else the body was read from a CAPE conversion (:func:`cape_conversion_of` ``body_path``):
      :data:`SMPL_LICENCE`, not redistributable;
    * else the body has the open body's topology: :data:`OPEN_LICENCE`, redistributable;
    * else (a body of unknown origin): :data:`UNKNOWN_LICENCE`, not redistributable.
    """
    data = provenance.get("data")
    cape_data = isinstance(data, dict) and data.get("source") == "cape"
    conversion = cape_conversion_of(body_path)
    fields = {"body": "body.npz", "vertices": f"{body.n_vertices:,}"}
    if cape_data or conversion is not None:
        licence = CAPE_LICENCE if cape_data else SMPL_LICENCE
        networks = (_TRAINED_ON_CAPE.format(data=data.get("path") or "of a CAPE release", cape_url=CAPE_LICENCE_URL)
                    if cape_data else _NOT_TRAINED_ON_CAPE)
        body_source = f"read from {conversion}" if conversion else "the body of the training data's conversion"
        return {"licence": licence, "redistributable": False,
                "attribution": ATTRIBUTION_SMPL.format(licence=licence, body_source=body_source, networks=networks,
                                                       smpl_url=SMPL_LICENCE_URL, **fields)}
    if body.topology_hash == _open_topology():
        return {"licence": OPEN_LICENCE, "redistributable": True,
                "attribution": ATTRIBUTION.format(body="body.npz", licence=OPEN_LICENCE)}
    return {"licence": UNKNOWN_LICENCE, "redistributable": False,
            "attribution": ATTRIBUTION_UNKNOWN.format(licence=UNKNOWN_LICENCE, **fields)}


def _in_tracked_models(path: str) -> bool:
    """Whether ``path`` lies in this repository's ``models/`` folder (tracked, shipped)."""
    models = os.path.realpath(os.path.join(ROOT, "models"))
    return os.path.realpath(os.path.abspath(path)).startswith(models + os.sep)


def body_frame(body: Body) -> tuple[str, str]:
    """``(up_axis, forward_axis)`` of the body's frame from its ``smpl_to_body``: the open body's
    Blender frame (Z up, facing -Y) or SMPL's (Y up, facing +Z: a CAPE conversion's body)."""
    if np.allclose(body.smpl_to_body, SMPL_TO_ZUP, atol=1e-5):
        return "Z", "-Y"
    if np.allclose(body.smpl_to_body, np.eye(3), atol=1e-5):
        return "Y", "+Z"
    raise ValueError(f"the body's frame (smpl_to_body {np.round(body.smpl_to_body, 3).tolist()}) is neither Z up facing -Y "
                     "nor SMPL's Y up facing +Z; a bundle manifest can describe only those")


def write_bundle(model: CAPE, body: Body, out_dir: str, name: str, *, outfits=OUTFITS, trained: bool,
                 provenance: dict, metrics: dict, description: str = "", body_path: str | None = None) -> str:
    """Export ``model`` with ``body`` into the bundle folder ``out_dir`` and validate it.

    The manifest's ``licence`` and ``redistributable`` and the ``ATTRIBUTION.md`` follow from the
    provenance and the body (:func:`bundle_licence`; ``body_path``: the file ``body`` was read
    from, to recognise a CAPE conversion's body).

    The bundle is assembled in a temporary folder next to ``out_dir`` and moved into place only
    once it validates, so a failed export never leaves a half-written bundle.
    """
    if model.graph.sizes[0] != body.n_vertices:
        raise ValueError(f"network has {model.graph.sizes[0]} vertices, body {body.n_vertices}")
    if len(outfits) != model.cfg.n_outfits:
        raise ValueError(f"{len(outfits)} outfit names for a network with {model.cfg.n_outfits} outfits")
    up, forward = body_frame(body)
    lic = bundle_licence(body, provenance, body_path)
    if not lic["redistributable"] and _in_tracked_models(out_dir):
        raise ValueError(f"refusing to write the bundle {name!r} into {out_dir}: it is not redistributable "
                         f"({lic['licence']}), and models/ is tracked by git and packaged into the extension. "
                         "Export it outside the repository's models/ (e.g. --out out/bundle-cape)")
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
            "licence": lic["licence"],
            "redistributable": lic["redistributable"],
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
            **({"motion": model.cfg.motion_spec().to_manifest()} if decoder_inputs(model)[3:] else {}),
            "units": "metres",
            "up_axis": up,
            "forward_axis": forward,
            "network": model.cfg.to_dict(),
            "onnx": {"opset": OPSET, "decoder_inputs": decoder_inputs(model), "decoder_outputs": ["offsets"],
                     "encoder_inputs": ["offsets"], "encoder_outputs": ["mean", "logvar"], **dec_info},
            "provenance": {"code_revision": git_revision(), "exported": datetime.date.today().isoformat(), **provenance},
            "metrics": metrics,
        }
        write_manifest(tmp, manifest)
        with open(os.path.join(tmp, "ATTRIBUTION.md"), "w", encoding="utf-8") as fh:
            fh.write(lic["attribution"])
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
    from .mesh import HIERARCHY_CACHE, cached_hierarchy

    return cached_hierarchy(body.vertices, body.faces, HIERARCHY_CACHE, n_down=n_down)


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
        write_bundle(model, body, a.out, name, trained=False, body_path=a.body,
                     provenance={"data": "none", "training": f"untrained: random initialisation, seed {a.seed}", "config": os.path.relpath(a.config, ROOT)},
                     metrics={}, description="Placeholder: an UNTRAINED network with the bundle format of a real one, "
                     "so that the extension can be built and tested. Its clothing is noise.")
    else:
        from .checkpoint import check_network_body, load_checkpoint, load_state, load_weights, save_weights

        if a.weights:
            model, meta = load_weights(a.weights)
            check_network_body(model, body, a.weights, a.body)
        else:
            hier = body_hierarchy(body)
            model, meta = load_checkpoint(a.checkpoint, hier)
            if a.save_weights:
                data = meta.get("provenance", {}).get("data")
                if isinstance(data, dict) and data.get("source") == "cape" and _in_tracked_models(a.save_weights):
                    raise SystemExit(f"--save-weights {a.save_weights}: weights trained on the CAPE dataset are not "
                                     "redistributable; keep them outside the repository's models/")
                os.makedirs(os.path.dirname(os.path.abspath(a.save_weights)), exist_ok=True)
                save_weights(a.save_weights, model, hier, load_state(a.checkpoint)["config"], meta)
                print(f"kept the network weights in {a.save_weights}")
        prov = meta.get("provenance", {})
        cfg_file = os.path.join(ROOT, prov.get("training", {}).get("config", ""))
        try:
            write_bundle(model, body, a.out, name, trained=True, provenance=prov, body_path=a.body,
                         metrics=meta.get("metrics", {}), description=meta.get("description") or config_rationale(cfg_file))
        except ValueError as exc:
            raise SystemExit(f"export: {exc}") from None
    print(f"wrote bundle {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
