"""Model bundles: a folder with ``bundle.json``, ``decoder.onnx``, ``encoder.onnx`` and a body asset.

Pure Python + numpy; onnxruntime is imported only when a bundle's networks are checked or run,
so a missing onnxruntime is reported as such (:class:`RuntimeMissing`).

The manifest is self-describing, so any ONNX client can run a bundle from it alone:

* decoder inputs ``z`` (B, latent_size), ``pose`` (B, 9 × len(condition_joints)): the
  conditioning joints' local rotation matrices (row-major, the order of ``condition_joints``,
  expressed in the bundle frame), ``outfit`` (B, len(outfits)) one-hot; output ``offsets``
  (B, vertex_count, 3) in ``units`` (metres), bundle frame, to add to the rest-pose body.
* encoder input ``offsets`` (B, vertex_count, 3); outputs ``mean`` and ``logvar`` (B, latent_size).
* the bundle frame is the body asset's: ``up_axis`` and ``forward_axis`` (the way the body faces).
* ``licence`` says under which terms the bundle may be used; the optional ``redistributable``
  (a bool) whether it may be shared or packaged (an extension zip): false for a bundle trained
  on the CAPE dataset or whose body is the user's SMPL mesh (both licensed non-commercial, not
  redistributable). A manifest without it (written before the key) counts as redistributable
  only under an open licence (:data:`OPEN_LICENCES`).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .atomic import replaced
from .body import Body
from .errors import CapeError

FORMAT = "cape-bundle"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MANIFEST = "bundle.json"
#: licences under which a bundle whose manifest has no ``redistributable`` may be shared
OPEN_LICENCES = ("Apache-2.0",)
REQUIRED_KEYS = (
    "format", "format_version", "name", "licence", "vertex_count", "topology_hash", "body",
    "decoder", "encoder", "latent_size", "outfits", "condition_joints", "units", "up_axis",
    "forward_axis", "provenance", "metrics",
)


class BundleError(CapeError):
    """A model bundle failed validation; the message names the bundle and the defect."""


class RuntimeMissing(ImportError):
    """onnxruntime cannot be imported in this Python."""


def import_onnxruntime():
    """Import onnxruntime or raise :class:`RuntimeMissing` with an actionable message."""
    try:
        import onnxruntime  # noqa: F401
    except Exception as exc:  # ImportError, or a broken binary wheel (OSError)
        raise RuntimeMissing(
            "onnxruntime is not available in this Python "
            f"({exc.__class__.__name__}: {exc}); reinstall the CAPE extension, which ships it"
        ) from exc
    return onnxruntime


@dataclass
class Bundle:
    """A validated bundle. Use :func:`load_bundle`."""

    path: str
    manifest: dict
    body: Body
    networks_checked: bool = False
    _sessions: dict = field(default_factory=dict, repr=False)

    # manifest accessors -------------------------------------------------
    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def latent_size(self) -> int:
        return int(self.manifest["latent_size"])

    @property
    def outfits(self) -> list[str]:
        return list(self.manifest["outfits"])

    @property
    def condition_joints(self) -> list[str]:
        return list(self.manifest["condition_joints"])

    @property
    def vertex_count(self) -> int:
        return int(self.manifest["vertex_count"])

    @property
    def trained(self) -> bool:
        return bool(self.manifest.get("trained", True))

    @property
    def motion(self):
        """The decoder's motion input (:class:`cape_addon.core.conditioning.MotionSpec`), or None
        for a pose-only bundle (validated by :func:`read_manifest`)."""
        from .conditioning import motion_spec

        return motion_spec(self.manifest)

    @property
    def licence(self) -> str:
        return self.manifest["licence"]

    @property
    def redistributable(self) -> bool:
        """Whether the bundle may be shared or packaged: :func:`is_redistributable`."""
        return is_redistributable(self.manifest)

    def file(self, key: str) -> str:
        return os.path.join(self.path, self.manifest[key])

    # onnx -----------------------------------------------------------------
    def session(self, which: str, threads: int = 0, spinning: bool = True):
        """onnxruntime InferenceSession for ``"decoder"`` or ``"encoder"`` (cached per thread
        count and spinning). ``spinning=False``: the intra-op threads sleep between runs instead
        of spinning on their cores (for one frame at a time: live preview)."""
        key = (which, threads, spinning)
        if key not in self._sessions:
            self._sessions[key] = _make_session(self.file(which), threads, self.path, spinning)
        return self._sessions[key]


def _make_session(path: str, threads: int, bundle_path: str, spinning: bool = True):
    ort = import_onnxruntime()
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    try:
        return ort.InferenceSession(path, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise BundleError(f"bundle {bundle_path!r}: {os.path.basename(path)} is not a loadable ONNX model ({first})") from exc


def is_redistributable(manifest: dict) -> bool:
    """A checked manifest's ``redistributable``; where it has none (a bundle written before the
    key), whether its licence is one of :data:`OPEN_LICENCES`."""
    r = manifest.get("redistributable")
    return r if isinstance(r, bool) else manifest.get("licence") in OPEN_LICENCES


def _err(path: str, msg: str) -> BundleError:
    return BundleError(f"bundle {path!r}: {msg}")


#: the largest sizes a manifest may declare: a hundredfold the shipped model's and more, far
#: below what would exhaust memory when the add-on allocates from them (z of a seed, the
#: condition of a batch, the offsets of a frame)
LIMITS = {"latent_size": 4096, "vertex_count": 2_000_000, "outfits": 256, "condition_joints": 256}


def read_manifest(path: str) -> dict:
    """Read and check ``bundle.json`` (keys, types, version); no other file is opened."""
    mpath = os.path.join(path, MANIFEST)
    if not os.path.isdir(path):
        raise _err(path, "is not a folder")
    if not os.path.isfile(mpath):
        raise _err(path, f"missing file {MANIFEST}")
    try:
        with open(mpath, encoding="utf-8") as fh:
            m = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _err(path, f"{MANIFEST} is not valid JSON ({exc})") from exc
    if not isinstance(m, dict):
        raise _err(path, f"{MANIFEST} must hold a JSON object")
    if m.get("format") != FORMAT:
        raise _err(path, f"{MANIFEST} is not a CAPE bundle manifest (format {m.get('format')!r}, expected {FORMAT!r})")
    if m.get("format_version") not in SUPPORTED_VERSIONS:
        raise _err(path, f"unknown format version {m.get('format_version')!r} (this add-on reads {list(SUPPORTED_VERSIONS)})")
    missing = [k for k in REQUIRED_KEYS if k not in m]
    if missing:
        raise _err(path, f"{MANIFEST} lacks {', '.join(missing)}")
    types = {
        "vertex_count": int, "latent_size": int, "outfits": list, "condition_joints": list,
        "topology_hash": str, "body": str, "decoder": str, "encoder": str, "units": str, "up_axis": str,
        "forward_axis": str, "provenance": dict, "metrics": dict, "name": str, "licence": str,
    }
    for k, t in types.items():
        if not isinstance(m[k], t) or (t is int and isinstance(m[k], bool)):
            raise _err(path, f"{MANIFEST}: {k} must be a {t.__name__}, got {type(m[k]).__name__}")
    if "redistributable" in m and not isinstance(m["redistributable"], bool):
        raise _err(path, f"{MANIFEST}: redistributable must be true or false, got {m['redistributable']!r}")
    if m["units"] != "metres":
        raise _err(path, f"units {m['units']!r} not supported (metres only)")
    if m["up_axis"] not in ("Z", "Y") or m["forward_axis"] not in ("-Y", "+Z"):
        raise _err(path, f"frame up {m['up_axis']!r} / forward {m['forward_axis']!r} not supported")
    if not m["outfits"] or not all(isinstance(o, str) for o in m["outfits"]):
        raise _err(path, "outfits must be a non-empty list of names")
    if m["latent_size"] < 1 or m["vertex_count"] < 3:
        raise _err(path, "latent_size and vertex_count must be positive")
    for key, most in LIMITS.items():  # before anything is allocated from them (a style code, a batch)
        n = m[key] if isinstance(m[key], int) else len(m[key])
        if n > most:
            raise _err(path, f"{MANIFEST}: {key} {'is' if isinstance(m[key], int) else 'has'} {n:,}, "
                             f"beyond the {most:,} this add-on accepts (a damaged or foreign manifest)")
    if "motion" in m:  # the decoder's motion input (cape_addon.core.conditioning)
        from .conditioning import MotionSpec, MotionSpecError

        try:
            MotionSpec.from_manifest(m["motion"])
        except MotionSpecError as exc:
            raise _err(path, f"{MANIFEST}: {exc}") from None
    for key in ("body", "decoder", "encoder"):  # files of the bundle, inside its folder
        f = m[key]
        inside = os.path.realpath(os.path.join(path, f))
        if os.path.isabs(f) or not inside.startswith(os.path.realpath(path) + os.sep):
            raise _err(path, f"{MANIFEST}: {key} {f!r} is not a file inside the bundle folder")
    return m


def _check_io(path, name, sess, expect_in, expect_out):
    """expect_*: list of (name, [dims]) where a dim of None is free (the batch)."""
    for kind, got, want in (("input", sess.get_inputs(), expect_in), ("output", sess.get_outputs(), expect_out)):
        got_names = [g.name for g in got]
        want_names = [w[0] for w in want]
        if got_names != want_names:
            raise _err(path, f"{name} has {kind}s {got_names}, expected {want_names}")
        for g, (wn, wshape) in zip(got, want):
            shape = list(g.shape)
            ok = len(shape) == len(wshape) and all(w is None or s == w for s, w in zip(shape, wshape))
            if not ok:
                pretty = ["B" if w is None else w for w in wshape]
                raise _err(path, f"{name} {kind} {wn!r} has shape {shape}, expected {pretty}")
            if g.type != "tensor(float)":
                raise _err(path, f"{name} {kind} {wn!r} is {g.type}, expected tensor(float)")


def load_bundle(path: str | os.PathLike, check_networks: bool = True) -> Bundle:
    """Load and validate a bundle folder.

    Raises :class:`BundleError` naming the first defect: missing file, unreadable or unknown
    manifest, body asset problems (NaN in the template, bad weights), vertex count or topology
    hash mismatch, corrupt ONNX, wrong ONNX input/output names or shapes. With
    ``check_networks`` the ONNX files are opened with onnxruntime (:class:`RuntimeMissing` if it
    cannot be imported).
    """
    path = os.path.abspath(os.fspath(path))
    m = read_manifest(path)
    for key in ("body", "decoder", "encoder"):
        f = os.path.join(path, m[key])
        if not os.path.isfile(f):
            raise _err(path, f"missing file {m[key]} ({key})")
    try:
        body = Body.load(os.path.join(path, m["body"]))
    except ValueError as exc:
        raise _err(path, f"body asset {m['body']}: {exc}") from exc
    if body.n_vertices != m["vertex_count"]:
        raise _err(path, f"vertex count mismatch: manifest says {m['vertex_count']}, body asset has {body.n_vertices}")
    if body.topology_hash != m["topology_hash"]:
        raise _err(path, f"topology hash mismatch: manifest {m['topology_hash'][:19]}…, body asset {body.topology_hash[:19]}…")
    missing = [j for j in m["condition_joints"] if j not in body.joint_names]
    if missing:
        raise _err(path, f"condition joints {missing} are not joints of the body asset")
    bundle = Bundle(path=path, manifest=m, body=body)
    if check_networks:
        check_bundle_networks(bundle)
    return bundle


def check_bundle_networks(bundle: Bundle) -> None:
    """Open both ONNX files and check their input/output names, shapes and types against the
    manifest. Raises :class:`BundleError` or :class:`RuntimeMissing`."""
    m, path = bundle.manifest, bundle.path
    nz, V, n_out = m["latent_size"], m["vertex_count"], len(m["outfits"])
    n_pose = 9 * len(m["condition_joints"])
    inputs = [("z", [None, nz]), ("pose", [None, n_pose]), ("outfit", [None, n_out])]
    if bundle.motion is not None:
        inputs += [("motion", [None, bundle.motion.size]), ("dynamics", [None, 1])]
    _check_io(path, "decoder.onnx", bundle.session("decoder"), inputs, [("offsets", [None, V, 3])])
    _check_io(path, "encoder.onnx", bundle.session("encoder"),
              [("offsets", [None, V, 3])], [("mean", [None, nz]), ("logvar", [None, nz])])
    bundle.networks_checked = True


def write_manifest(path: str, manifest: dict) -> None:
    """Write ``bundle.json`` (sorted keys, 2-space indent, NaN refused)."""
    def _clean(o):
        if isinstance(o, float) and not math.isfinite(o):
            raise ValueError("manifest values must be finite")
        if isinstance(o, dict):
            return {k: _clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [_clean(v) for v in o]
        if isinstance(o, np.generic):
            return o.item()
        return o
    text = json.dumps(_clean(manifest), indent=2, sort_keys=True) + "\n"
    with replaced(os.path.join(path, MANIFEST), "bundle manifest") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
