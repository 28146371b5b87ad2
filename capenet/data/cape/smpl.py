"""The user's SMPL model file (``.npz`` or ``.pkl``) and the SMPL-topology body asset built from it."""
from __future__ import annotations

import os
import pickle
import re
from dataclasses import dataclass

import numpy as np

from cape_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, Body

from .common import check_finite, fail
from .meshes import check_faces

__all__ = ["SmplModel", "load_smpl_model", "require_model", "build_body"]

#: the keys an SMPL model file needs for the body asset (the text of the conversion advice)
MODEL_KEYS = "J_regressor, weights, kintree_table, v_template, f"


@dataclass
class SmplModel:
    """The parts of a user's SMPL model file that the body asset needs."""

    path: str
    weights: np.ndarray  # (V, 24) float64, rows sum to 1
    J_regressor: np.ndarray  # (24, V) float64
    parents: np.ndarray  # (24,) int64, SMPL's tree
    v_template: np.ndarray | None  # (V, 3) float64
    faces: np.ndarray | None  # (F, 3) int64

    @property
    def n_vertices(self) -> int:
        return int(self.weights.shape[0])


# ======================================================================== restricted unpickling
class _ChumpyStub:
    """Stands in for a chumpy object while unpickling an SMPL model, without chumpy: keeps the
    pickled state (a plain ``chumpy.Ch`` keeps its array under ``x``)."""

    _chumpy_class = "chumpy"

    def __new__(cls, *args, **kwargs):
        return object.__new__(cls)

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self._state = state


_PICKLE_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"),
    ("_codecs", "encode"), ("collections", "OrderedDict"),
}
_PICKLE_BUILTINS = {"object", "set", "frozenset", "list", "dict", "tuple", "int", "float", "complex", "bytes",
                    "bytearray", "str", "bool", "slice"}
_SPARSE = re.compile(r"^(csc|csr|coo|lil|dok|bsr|dia)_(matrix|array)$")


class _SmplUnpickler(pickle.Unpickler):
    """Admits only what an SMPL model pickle holds: numpy arrays, scipy sparse matrices, plain
    containers, and chumpy objects (as :class:`_ChumpyStub`)."""

    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (_ChumpyStub,), {"_chumpy_class": f"{module}.{name}"})
        if (module, name) in _PICKLE_ALLOWED or (module in ("builtins", "__builtin__") and name in _PICKLE_BUILTINS):
            return super().find_class(module, name)
        if module.startswith("scipy.sparse") and _SPARSE.match(name):
            try:
                return super().find_class(module, name)
            except (ImportError, AttributeError):  # old private module paths
                import scipy.sparse
                return getattr(scipy.sparse, name)
        raise pickle.UnpicklingError(f"{module}.{name}")


def _load_pickle(path: str) -> dict:
    try:
        with open(path, "rb") as fh:
            obj = _SmplUnpickler(fh, encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise fail(f"{path}: the pickle refers to {exc}, which an SMPL model does not hold; not loading it "
                   f"(convert the model to .npz with the keys {MODEL_KEYS})") from exc
    except Exception as exc:
        raise fail(f"{path}: unreadable pickle ({type(exc).__name__}: {exc}); convert the model to .npz") from exc
    if not isinstance(obj, dict):
        raise fail(f"{path}: the pickle holds a {type(obj).__name__}, not an SMPL model dict")
    return obj


def _as_array(value, key: str, path: str) -> np.ndarray:
    if isinstance(value, _ChumpyStub):
        st = getattr(value, "_state", None)
        x = st.get("x") if isinstance(st, dict) else None
        if isinstance(x, np.ndarray) and x.dtype.kind in "biuf":
            return x
        raise fail(f"{path}: {key} is a chumpy expression ({value._chumpy_class}) that needs chumpy to evaluate; "
                   f"convert the model to .npz where chumpy is installed, e.g. "
                   f"np.savez(out, **{{k: np.array(v) for k, v in model.items() if k in ('J_regressor','weights','kintree_table','v_template','f')}}) "
                   f"with J_regressor as a dense array")
    if hasattr(value, "toarray") and not isinstance(value, np.ndarray):
        return np.asarray(value.toarray())
    a = np.asarray(value)
    if a.dtype.kind not in "biuf":
        raise fail(f"{path}: {key} is not a numeric array ({a.dtype})")
    return a


# ======================================================================== the model file
def _model_dict(path: str) -> dict:
    """The key → value dict of an SMPL model file, ``.pkl`` (restricted unpickler) or ``.npz``."""
    if not os.path.isfile(path):
        raise fail(f"{path}: no such file (the SMPL model, e.g. SMPL_NEUTRAL.npz or basicModel_neutral_lbs_10_207_0_v1.0.0.pkl)")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".pkl":
        return _load_pickle(path)
    if ext != ".npz":
        raise fail(f"{path}: unsupported SMPL model file {ext!r} (use .npz or .pkl)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as exc:
        raise fail(f"{path}: holds object arrays ({exc}); re-save it with plain arrays (J_regressor dense)") from exc
    except Exception as exc:
        raise fail(f"{path}: not a readable npz file ({type(exc).__name__}: {exc})") from exc


def _parents(kt, par, path: str) -> np.ndarray:
    """SMPL's (24,) parents from ``kintree_table`` (2, 24), else from ``parents``; checked to be SMPL's tree."""
    if kt is not None:
        kt = np.asarray(kt).astype(np.int64)
        if kt.shape != (2, 24):
            raise fail(f"{path}: kintree_table has shape {kt.shape}, expected (2, 24)")
        parents = np.full(24, -1, np.int64)
        for p, j in zip(kt[0], kt[1]):
            if not 0 <= j < 24:
                raise fail(f"{path}: kintree_table names joint {j}")
            parents[j] = p if 0 <= p < 24 else -1
    else:
        parents = np.asarray(par).astype(np.int64).reshape(-1)
        parents = np.where((parents >= 0) & (parents < 24), parents, -1)
    if tuple(parents.tolist()) != SMPL_PARENTS:
        raise fail(f"{path}: the kinematic tree is not SMPL's 24-joint tree (parents {parents.tolist()})")
    return parents


def _skinning_shapes(W, Jr, path: str) -> tuple[np.ndarray, np.ndarray]:
    """``(weights (V, 24), J_regressor (24, V))`` as float64, their shapes checked."""
    W = np.asarray(W, np.float64)
    Jr = np.asarray(Jr, np.float64)
    if W.ndim != 2 or W.shape[1] != 24:
        raise fail(f"{path}: weights have shape {W.shape}; expected (V, 24): the 24-joint SMPL model (not SMPL+H/SMPL-X)")
    if Jr.shape != (24, W.shape[0]):
        raise fail(f"{path}: J_regressor has shape {Jr.shape}, expected (24, {W.shape[0]})")
    return W, Jr


def _normalised_weights(W: np.ndarray, Jr: np.ndarray, path: str) -> np.ndarray:
    """The weights with rows summing to 1, both arrays checked finite, the weights non-negative."""
    for name, a in (("weights", W), ("J_regressor", Jr)):
        check_finite(a, f"{path}: {name}")
    if (W < -1e-6).any():
        raise fail(f"{path}: negative skinning weights")
    W = np.clip(W, 0.0, None)
    s = W.sum(1, keepdims=True)
    if (s <= 0).any():
        raise fail(f"{path}: a vertex has no skinning weight")
    return W / s


def load_smpl_model(path: str) -> SmplModel:
    """Read a user's SMPL model (``.npz`` or ``.pkl``, standard SMPL keys).

    Needs ``J_regressor`` (24, V) (dense, or scipy sparse in a pickle), ``weights`` (V, 24),
    ``kintree_table`` (2, 24) (or ``parents`` (24,)); ``v_template`` (V, 3) and ``f`` (F, 3) are
    used when present. The tree must be SMPL's 24-joint tree.
    """
    path = os.fspath(path)
    d = _model_dict(path)

    def get(*keys):
        for k in keys:
            if k in d and d[k] is not None:
                return _as_array(d[k], k, path)
        return None

    W, Jr = get("weights", "lbs_weights"), get("J_regressor")
    kt, par = get("kintree_table"), get("parents")
    missing = [k for k, v in (("J_regressor", Jr), ("weights", W), ("kintree_table", kt if kt is not None else par)) if v is None]
    if missing:
        raise fail(f"{path}: missing key {', '.join(missing)} (the file has: {', '.join(sorted(map(str, d))) or 'nothing'})")
    W, Jr = _skinning_shapes(W, Jr, path)
    parents = _parents(kt, par, path)
    W = _normalised_weights(W, Jr, path)
    V = W.shape[0]
    vt, f = get("v_template"), get("f", "faces")
    if vt is not None:
        vt = np.asarray(vt, np.float64)
        if vt.shape != (V, 3):
            raise fail(f"{path}: v_template has shape {vt.shape}, expected ({V}, 3)")
        check_finite(vt, f"{path}: v_template")
    if f is not None:
        f = check_faces(f, V, f"{path}: f")
    return SmplModel(path, W, Jr, parents, vt, f)


def require_model(smpl_model) -> SmplModel:
    """The :class:`SmplModel` given, or read from the path given; an error when there is none."""
    if smpl_model is None:
        raise fail("an SMPL model is required (--smpl-model PATH to your SMPL_*.npz or .pkl): the body asset's "
                   "joints and skinning weights come from it")
    return smpl_model if isinstance(smpl_model, SmplModel) else load_smpl_model(os.fspath(smpl_model))


def build_body(vertices: np.ndarray, faces: np.ndarray, model: SmplModel, where: str = "body") -> Body:
    """A :class:`Body` in the SMPL frame: the given rest vertices and faces, SMPL's joints
    regressed from the vertices by the model's ``J_regressor``, the model's weights."""
    v = np.asarray(vertices, np.float64)
    if v.shape != (model.n_vertices, 3):
        raise fail(f"{where}: vertex count mismatch: the template has {len(v)} vertices, the SMPL model {model.path} {model.n_vertices}")
    body = Body(vertices=v, faces=check_faces(faces, len(v), where), joints=model.J_regressor @ v,
                parents=np.array(SMPL_PARENTS, np.int64), joint_names=tuple(SMPL_JOINT_NAMES),
                weights=model.weights.copy(), smpl_to_body=np.eye(3))
    try:
        body.validate(where)
    except ValueError as exc:
        raise fail(str(exc)) from exc
    return body
