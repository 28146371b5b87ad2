"""Reader for the public CAPE dataset: the user's licensed files → the project's packed layout.

The CAPE dataset and SMPL are licensed for non-commercial research and may not be
redistributed: nothing of them is in this repository. A user who holds them converts them with

    python -m capenet.data.cape_reader --data /path/to/cape_release --out data/cape/male \\
        --smpl-model /path/to/SMPL_NEUTRAL.npz [--gender male|female|all] [--split official|random]

and gets a folder in the layout of :mod:`capenet.data.layout` (``<phase>_disp/pose/rot/
clo_label/seq.npy``, ``meta.json``) plus ``body.npz``, a :class:`cape_addon.core.body.Body`
asset of the dataset's topology, so that training needs nothing else. The output folder is the
user's (``data/`` is git-ignored); it holds licensed material and must not be committed or
shared. ``docs/cape-dataset.md`` walks through it.

What follows the official code (qianlim/CAPE ``lib/prep_data.py``, ``data/dataset_configs.py``;
qianlim/cape_utils ``dataset_utils.py``) is a fact about its behaviour re-stated here; none of its
code is used.

Inputs
------
*Raw release* (``layout="raw"``)::

    <data>/sequences/<subject>/<outfit>_<motion>/<outfit>_<motion>.<frame:06d>.npz
        pose (72,) SMPL axis-angle, v_cano (V, 3) clothed body unposed to the canonical pose,
        v_posed (V, 3), transl (3,)            -- only pose and v_cano are read
    <data>/minimal_body_shape/<subject>/<subject>_minimal.npy     (V, 3) canonical pose
    <data>/misc/smpl_tris.npy       (F, 3) the triangle list (used for body.npz when present)
    <data>/misc/subj_genders.pkl    {subject: "male" | "female"} (read for --gender)

Displacements are ``v_cano − minimal`` of the frame's subject, in metres, in the SMPL frame
(Y up, facing +Z), which is the body frame here (``smpl_to_body`` = identity), so the stored
rotations are ``rodrigues(pose)`` (24 matrices, row-major). The first and last ``drop`` (2)
frames of each sequence are dropped (the official ``cut_first``: CAPE's redundant A-poses), every
other frame is kept (the official ``sample_rate`` 1), so the data is at CAPE's capture rate,
60 fps (``meta.json["fps"]``). A sequence is one folder of one subject: its id is
``"<subject>/<outfit>_<motion>"``. Frame files are the folder's files named
``<anything>.<digits>.npz``, ordered by the number.

Outfits: the folder name's prefix up to the first underscore, in CAPE's one-hot order
``shortlong, shortshort, longshort, longlong``. The release also has other garments (e.g.
``blazerlong``, ``poloshort``, ``shirtshort``); like the official packing, which takes the four
types only, their folders are left out (one summary line, counts per prefix, in the log and
``meta.json["skipped_outfits"]``) unless ``outfit_map`` maps them (``{"poloshort":
"shortshort"}``).

Splits are by sequence, never by frame (:func:`plan_raw`):

* ``split="official"`` (the default): the official train/test protocol, written as data below
  (:data:`OFFICIAL_SUBJECTS`, :func:`official_phase`): per gender its subjects, its test motions
  (the same for every subject), the two-trial rule of the subjects captured twice, and the
  motions it excludes (``running_on_the_spot``, ``jumping_jacks``). Folders it does not use are
  left out and listed in ``meta.json["skipped"]``.
* ``split="random"``: a deterministic seeded split (each id ranked by SHA-256 of
  ``"<seed>:<id>"``; the first ``round(test_fraction × n)`` go to test), whatever the listing order.
* ``test_sequences`` (glob patterns matched against the id, the folder name or the motion name)
  or ``test_subjects``: the test set as given.

``gender`` (``male``, ``female``, ``all``) keeps the subjects of that gender, read from
``misc/subj_genders.pkl`` (a restricted unpickler that admits plain containers and strings only),
else from the official subject lists; default ``male`` with the official split (as the official
packing script, one dataset per gender), ``all`` otherwise.

Corrupt frames: every frame is checked before anything is written (:func:`probe_frame`), and
what only a full read finds (a NaN vertex, a damaged member) is caught while writing. Like the
official packing, which skips and lists the frames it cannot load, such frames are skipped; they
are counted in ``meta.json["bad_frames"]`` (count, files, reasons), and the conversion fails, naming
the first, only when they are more than ``max_bad_frames`` (default 1 %) of the frames.

*Packed training files* (``layout="packed"``), as the official ``lib/prep_data.py`` writes them::

    <dataset>/<phase>/<phase>_disp.npy (N, V, 3), <phase>_pose.npy (N, 72), <phase>_rot.npy (N, 216),
    <phase>_clo_label.npy (N, 4)         for phase in train, test (the given split is kept)
    <dataset>/stats.txt, <dataset>/broken_frames.txt

or with the same files directly in ``<data>`` (``<data>/train_disp.npy``, ...). Sequence ids come
from a ``<phase>_seq.npy`` sidecar (N,) int next to the phase's files, else from ``stats.txt``
(the official packing lists each phase's sequences there, ``<first> - <last>: <subject> <motion>
<outfit>, <n> frames``; ids ``"<subject>/<outfit>_<motion>"`` as for the raw release), else
pseudo-sequences are cut wherever the outfit label changes or some joint's local rotation jumps
by more than ``pose_jump`` radians (default 0.5 rad, ~29°) between consecutive frames: at 60 fps
real motion stays well below that, while the concatenation of two recordings rarely does. This is
a heuristic (a cut may be missed between two recordings that happen to join smoothly, or added
inside a very fast motion); the ids only group frames, the split itself is the given files'.
``rot`` is recomputed from ``pose``; the stored one is checked against it on CAPE's 14
conditioning joints (differences at the other joints, e.g. a zeroed root, are only reported in
``meta.json``). The frames ``broken_frames.txt`` lists are recorded in ``meta.json["notes"]``.

Clothing vertices: the official test error is measured on a fixed set of SMPL vertices (its
``data/clothing_verts_idx.npy``, in the user's copy of the official code). Given with
``clothing_verts`` (or found at ``<data>/misc/clothing_verts_idx.npy``), it is stored as
``clothing_vertices.npy`` with ``meta.json["clothing_vertices"]``; :func:`capenet.data.layout.recorded_clothing`
reads it back for evaluation.

The body asset
--------------
Vertices: the mean minimal body of the converted subjects (raw default), SMPL's ``v_template``
(``template="smpl"``, the packed default) or a mesh/array file the user gives; faces: the user's
``faces`` file (``.obj``/``.ply``/``.npy``/``.npz``, read in file order, never re-indexed),
else the template file's, else the release's ``misc/smpl_tris.npy``, else the model's ``f``;
joints: the model's ``J_regressor`` applied to these vertices; skinning weights, kinematic tree:
the user's SMPL model (``.npz`` or ``.pkl`` with the standard keys ``J_regressor, weights,
kintree_table, v_template, f``). A ``.pkl`` is unpickled with a restricted unpickler that only
admits numpy arrays, scipy sparse matrices and plain containers; chumpy objects (the official SMPL
pickles hold some) are read without chumpy when they are plain arrays, otherwise the error says to
convert the model to ``.npz``. Pickle is still only for the user's own, trusted model file.

Memory: frames are streamed into the output ``.npy`` memmap one sequence chunk at a time
(:class:`capenet.data.layout.SequenceSource` into :func:`capenet.data.layout.write_dataset`),
without holding all sequences in memory. Everything is written into a temporary
sub-folder first and moved into place at the end, so a failed conversion leaves a previous
dataset in ``out`` untouched. A conversion whose inputs (file names, sizes, times) and options
are unchanged is skipped (``reuse=True``).
"""
from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import os
import pickle
import re
import shutil
import sys
import zipfile
from collections import Counter
from dataclasses import dataclass, replace
from typing import Callable, Iterable, Mapping, Sequence as Seq

import numpy as np

from cape_addon.core.body import (
    CONDITION_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, Body, smpl_pose_to_rotmats, topology_hash,
)
from cape_addon.core.npzio import npy_header

from .layout import OUTFITS, SequenceSource, write_dataset

#: the phases of a CAPE release (its own train/test split; training holds out validation frames)
PHASES = ("train", "test")

__all__ = [
    "CapeDataError", "RawSequence", "RawPlan", "SmplModel", "SequenceSource", "DEFAULT_FPS", "DROP_FRAMES",
    "MAX_BAD_FRAMES", "OFFICIAL_SUBJECTS", "OFFICIAL_EXCLUDED_MOTIONS", "convert", "convert_raw", "convert_packed",
    "detect_layout", "scan_raw", "plan_raw", "split_sequences", "official_phase", "official_gender",
    "load_subject_genders", "outfit_of", "parse_outfit_map", "load_minimal_bodies", "read_frame", "probe_frame",
    "read_mesh", "load_faces", "load_smpl_model", "build_body", "pseudo_sequence_ids", "rodrigues_flat",
    "read_stats_txt", "load_clothing_vertices", "main",
]

#: CAPE's capture rate. The official packing (qianlim/CAPE lib/prep_data.py) says "CAPE data are
#: captured at 60FPS" and its dataset configs pack with sample_rate 1, so the packed files are at
#: 60 fps as well.
DEFAULT_FPS = 60.0
#: frames dropped at each end of a sequence: the official configs' cut_first = 2, applied to both
#: ends of the sorted frame list (lib/prep_data.py), before broken frames are skipped
DROP_FRAMES = 2
#: default largest fraction of unreadable/corrupt frames that is skipped rather than fatal
MAX_BAD_FRAMES = 0.01
FRAME_KEYS = ("pose", "v_cano")  # the keys read; v_posed and transl are not needed
FRAME_RE = re.compile(r"^(?P<stem>.+)\.(?P<frame>\d+)\.npz$")
PACKED_ARRAYS = ("disp", "pose", "clo_label")  # required; rot is checked when present
BODY_FILE = "body.npz"
MINIMAL_FILE = "minimal_bodies.npz"
CLOTHING_FILE = "clothing_vertices.npy"
#: files of the release's misc/ folder that are read
MISC_FACES = os.path.join("misc", "smpl_tris.npy")
MISC_GENDERS = os.path.join("misc", "subj_genders.pkl")
#: the official code's clothing-vertex index file (qianlim/CAPE data/clothing_verts_idx.npy: the
#: SMPL vertices its test error is measured on, head, fingers and toes left out); found here in
#: the release's misc/ when the user put it there, else given with --clothing-verts
MISC_CLOTHING = os.path.join("misc", "clothing_verts_idx.npy")
_PARTIAL = ".cape_reader.partial"
_CHUNK = 256


class CapeDataError(ValueError):
    """A defect of the user's CAPE data or model files; the message names the file."""


def _fail(msg: str) -> CapeDataError:
    return CapeDataError(" ".join(str(msg).split()))  # one line


# ======================================================================== outfits
def parse_outfit_map(spec) -> dict[str, str | None]:
    """``{"blazerlong": "longlong", "jerseyshort": None}`` from a dict, ``"a=b,c=skip"`` or a
    list of such strings. ``None``/``"skip"`` skips those folders."""
    if spec is None:
        return {}
    items: list[tuple[str, str | None]] = []
    if isinstance(spec, Mapping):
        items = list(spec.items())
    else:
        parts = [spec] if isinstance(spec, str) else list(spec)
        for part in parts:
            for tok in str(part).split(","):
                tok = tok.strip()
                if not tok:
                    continue
                if "=" not in tok:
                    raise _fail(f"outfit map entry {tok!r} is not NAME=OUTFIT (OUTFIT one of {', '.join(OUTFITS)} or skip)")
                k, v = tok.split("=", 1)
                items.append((k, v))
    out: dict[str, str | None] = {}
    for k, v in items:
        k = str(k).strip().lower()
        v = None if v is None else str(v).strip().lower()
        if v in (None, "", "skip", "none"):
            out[k] = None
        elif v in OUTFITS:
            out[k] = v
        else:
            raise _fail(f"outfit map {k}={v}: {v!r} is not one of {', '.join(OUTFITS)} (or skip)")
    return out


def outfit_of(folder: str, outfit_map: Mapping[str, str | None] | None = None, where: str | None = None):
    """Outfit of a sequence folder name ``<outfit>_<sequence>``.

    Returns:
        ``(index into OUTFITS or None when mapped to skip, prefix as found, motion name)``.
    Raises:
        CapeDataError for a name without an outfit prefix or an unknown prefix.
    """
    where = where or folder
    prefix, sep, motion = folder.partition("_")
    if not sep or not prefix or not motion:
        raise _fail(f"{where}: cannot read the outfit from folder name {folder!r} (expected <outfit>_<sequence>, e.g. longlong_ATUsquat)")
    mapping: dict[str, str | None] = {o: o for o in OUTFITS}
    mapping.update(outfit_map or {})
    key = prefix.lower()
    if key not in mapping:
        raise _fail(
            f"{where}: unknown outfit {prefix!r} (known: {', '.join(OUTFITS)}); map it with "
            f"--outfit-map {key}=<outfit> or leave it out with --outfit-map {key}=skip")
    target = mapping[key]
    return (None if target is None else OUTFITS.index(target)), prefix, motion


# ======================================================================== official protocol
# The official train/test protocol of the CAPE release, written here as data (facts, not code):
# qianlim/CAPE, data/dataset_configs.py, the dictionaries dataset_male_4clotypes and
# dataset_female_4clotypes that lib/prep_data.py packs (README: "31036 training and 5128 test
# examples" male, "21090 training and 5441 test" female). prep_data.py takes, per subject of the
# gender's list, the folders sequences/<subject>/<outfit>_<motion> whose outfit is one of the four
# types and whose motion is, by exact name, on the phase's motion list and not excluded; other
# folders are not packed. The split is therefore by motion: the same motions are test for every
# subject, and train and test never share a motion (the trial rule below aside).
OFFICIAL_SOURCE = "qianlim/CAPE data/dataset_configs.py (dataset_male_4clotypes, dataset_female_4clotypes)"

#: the subjects of each gender's protocol (train and test alike). The release has more subjects
#: (e.g. 00096, 00145, 03375, 03383); the official configs leave them out.
OFFICIAL_SUBJECTS = {
    "male": ("03284", "00215", "00127", "00122", "00032", "02474", "03394"),
    "female": ("00159", "00134", "03223", "03331"),
}

#: "group 1": the motions most subjects were captured with (all but 00134 and 03375)
OFFICIAL_GROUP1_MOTIONS = frozenset({
    "ballerina_spin", "ATUsquat", "basketball", "bend_back_and_front", "bend_twist", "chicken_wings",
    "flying_eagle", "hips", "improvise", "jumping_jacks", "move_arms", "move_shoulders", "pose_model", "punching",
    "ROM_lower", "ROM_upper", "rotate_hips", "running_on_the_spot", "shoulders_mill", "simple", "soccer",
    "squats", "twist_tilt", "tilt_twist_left", "twist_tilt_left", "walk_march",
})
#: group-1 motions reserved for test ("completely unseen in training"); the others train
OFFICIAL_GROUP1_TEST = frozenset({"ballerina_spin", "soccer", "pose_model", "bend_twist"})

#: "group 2" (00134, 03375): two trials per motion, folders "<outfit>_<motion>_trial<k>"; used by
#: the female protocol only. Trained on: trial 1 of these (trial 2 unused) ...
OFFICIAL_GROUP2_TRAIN = frozenset({"athletics", "ATUsquat", "badminton", "basketball", "ballet1", "box",
                                   "frisbee", "golf", "row", "swim", "twist_tilt", "volleyball"})
#: ... "seen" test motions: trial 1 trained on, trial 2 test ...
OFFICIAL_GROUP2_SEEN = frozenset({"climb", "ski"})
#: ... "unseen" test motions: trial 2 test, trial 1 not used at all.
OFFICIAL_GROUP2_UNSEEN = frozenset({"twist", "soccer"})

#: motions never packed ("excluded due to too much dynamics"), for both genders
OFFICIAL_EXCLUDED_MOTIONS = frozenset({"running_on_the_spot", "jumping_jacks"})

GENDERS = ("male", "female")


def _official_motions(gender: str) -> dict[str, frozenset]:
    g1_train = OFFICIAL_GROUP1_MOTIONS - OFFICIAL_GROUP1_TEST
    if gender == "male":  # the male protocol lists group 1 only
        return {"train": g1_train, "test": OFFICIAL_GROUP1_TEST}
    return {"train": g1_train | {f"{m}_trial1" for m in OFFICIAL_GROUP2_TRAIN | OFFICIAL_GROUP2_SEEN},
            "test": OFFICIAL_GROUP1_TEST | {f"{m}_trial2" for m in OFFICIAL_GROUP2_SEEN | OFFICIAL_GROUP2_UNSEEN}}


def official_gender(subject: str) -> str | None:
    """The protocol (``"male"``/``"female"``) whose subject list has ``subject``, else None."""
    return next((g for g, subs in OFFICIAL_SUBJECTS.items() if subject in subs), None)


def official_phase(subject: str, motion: str) -> tuple[str | None, str]:
    """``("train" | "test" | None, reason)`` of the folder ``<outfit>_<motion>`` of ``subject``
    under the official protocol (exact motion names, as the official packing matches them)."""
    gender = official_gender(subject)
    if gender is None:
        return None, f"subject {subject} is in neither official subject list"
    if motion in OFFICIAL_EXCLUDED_MOTIONS:
        return None, f"motion {motion} is excluded by the official protocol (too much dynamics)"
    lists = _official_motions(gender)
    for phase in ("train", "test"):
        if motion in lists[phase]:
            return phase, f"official {gender} {phase} motion"
    base, _, trial = motion.rpartition("_trial")
    if base and trial == "1" and base in OFFICIAL_GROUP2_UNSEEN:
        return None, f"motion {motion}: trial 1 of an unseen test motion is not used by the official protocol"
    return None, f"motion {motion} is on neither official {gender} motion list"


class _PlainUnpickler(pickle.Unpickler):
    """Admits plain containers and strings only (no classes, no callables but ``_codecs.encode``,
    which protocol-2 pickles use to rebuild bytes)."""

    _OK = {(m, n) for m in ("builtins", "__builtin__") for n in ("dict", "list", "tuple", "set", "frozenset", "str",
                                                                   "bytes", "unicode")} | {("_codecs", "encode")}

    def find_class(self, module, name):
        if (module, name) in self._OK:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name}")


def load_subject_genders(path: str) -> dict[str, str]:
    """``{subject: "male" | "female"}`` from the release's ``misc/subj_genders.pkl`` (a pickled
    dict subject → gender, as the official utilities read it), unpickled with
    :class:`_PlainUnpickler`; it may name subjects the release does not ship."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            obj = _PlainUnpickler(fh, encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise _fail(f"{path}: the pickle refers to {exc}; a gender list holds only strings, not loading it") from exc
    except Exception as exc:
        raise _fail(f"{path}: unreadable pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict):
        raise _fail(f"{path}: holds a {type(obj).__name__}, expected a dict subject -> gender")
    text = lambda v: v.decode("latin1") if isinstance(v, bytes) else v  # noqa: E731
    out = {}
    for k, v in obj.items():
        k, v = text(k), text(v)
        if not isinstance(k, str) or not isinstance(v, str) or v.strip().lower() not in GENDERS:
            raise _fail(f"{path}: entry {k!r}: {v!r} is not a subject's gender (male or female)")
        out[k.strip()] = v.strip().lower()
    return out


# ======================================================================== raw scan
@dataclass
class RawSequence:
    """One sequence folder of the raw release (frames listed, not loaded)."""

    subject: str
    folder: str  # "<outfit>_<sequence>"
    outfit: int  # index into OUTFITS
    outfit_prefix: str  # the folder's prefix as found (e.g. "blazerlong" when mapped)
    motion: str
    files: list[str]  # frame files kept, in frame order (first/last `drop` removed)
    frames: list[int]  # their frame numbers
    n_release: int  # frame files found in the folder
    n_bad: int = 0  # of the kept frames, how many were skipped as unreadable or corrupt

    @property
    def name(self) -> str:
        return f"{self.subject}/{self.folder}"

    @property
    def n_frames(self) -> int:
        return len(self.files)

    @property
    def info(self) -> dict:
        return {"subject": self.subject, "folder": self.folder, "outfit": OUTFITS[self.outfit],
                "outfit_folder": self.outfit_prefix, "motion": self.motion,
                "first_frame": self.frames[0], "last_frame": self.frames[-1],
                "frames_in_release": self.n_release, **({"bad_frames_skipped": self.n_bad} if self.n_bad else {})}


def _csv(values) -> list[str] | None:
    if values is None:
        return None
    if isinstance(values, str):
        values = [values]
    out = [t.strip() for v in values for t in str(v).split(",") if t.strip()]
    return out


def scan_raw(data: str, subjects=None, outfit_map=None, drop: int = DROP_FRAMES):
    """List the sequences of a raw CAPE release.

    Args:
        data: the release folder (holds ``sequences/`` and ``minimal_body_shape/``).
        subjects: subject folder names to keep (default all).
        outfit_map: see :func:`parse_outfit_map`.
        drop: frames dropped at each end of every sequence.
    Returns:
        ``(sequences, skipped)``: a list of :class:`RawSequence` sorted by id, and a list of
        ``{"sequence", "reason"}`` for folders left out (no frame files, too short, an outfit mapped
        to skip, or an outfit other than the four types and not in ``outfit_map``: those also
        carry ``"outfit"``, the folder's prefix; see :func:`skipped_outfits`).
    """
    data = os.fspath(data)
    if not os.path.isdir(data):
        raise _fail(f"{data}: no such folder")
    root = os.path.join(data, "sequences")
    if not os.path.isdir(root):
        raise _fail(f"{data}: missing folder sequences/ (the raw CAPE release has sequences/<subject>/<outfit>_<sequence>/*.npz; "
                    f"for the packed training files use --packed)")
    omap = parse_outfit_map(outfit_map)
    found = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
    want = _csv(subjects)
    if want:
        unknown = [s for s in want if s not in found]
        if unknown:
            raise _fail(f"{root}: no subject folder {', '.join(unknown)} (found: {', '.join(found) or 'none'})")
        found = [s for s in found if s in want]
    seqs: list[RawSequence] = []
    skipped: list[dict] = []
    for subject in found:
        sdir = os.path.join(root, subject)
        for folder in sorted(os.listdir(sdir)):
            fdir = os.path.join(sdir, folder)
            if not os.path.isdir(fdir):
                continue
            numbered = []
            for fn in os.listdir(fdir):
                m = FRAME_RE.match(fn)
                if m:
                    numbered.append((int(m.group("frame")), fn))
            if not numbered:
                skipped.append({"sequence": f"{subject}/{folder}", "reason": "no <name>.<frame>.npz files"})
                continue
            prefix, sep, rest = folder.partition("_")
            key = prefix.lower()
            if not (sep and prefix and rest):
                skipped.append({"sequence": f"{subject}/{folder}", "reason": "no <outfit>_ prefix in the folder name"})
                continue
            if key not in OUTFITS and key not in omap:
                # the official packing takes the four outfit types only; other garments
                # (blazerlong, poloshort, shirtshort, ...) are left out unless mapped
                skipped.append({"sequence": f"{subject}/{folder}", "reason": f"outfit {prefix} is not one of the four types",
                                "outfit": prefix})
                continue
            outfit, prefix, motion = outfit_of(folder, omap, where=fdir)
            if outfit is None:
                skipped.append({"sequence": f"{subject}/{folder}", "reason": f"outfit {prefix} mapped to skip"})
                continue
            numbered.sort()
            for (a, fa), (b, fb) in zip(numbered, numbered[1:]):
                if a == b:
                    raise _fail(f"{fdir}: two files for frame {a}: {fa}, {fb}")
            kept = numbered[drop:len(numbered) - drop] if drop > 0 else numbered
            if not kept:
                skipped.append({"sequence": f"{subject}/{folder}", "reason": f"only {len(numbered)} frames"})
                continue
            seqs.append(RawSequence(subject, folder, outfit, prefix, motion,
                                    [os.path.join(fdir, fn) for _, fn in kept], [n for n, _ in kept], len(numbered)))
    if not seqs:
        raise _fail(f"{root}: no sequences found (expected <subject>/<outfit>_<sequence>/<sequence>.<frame:06d>.npz"
                    + (f"; left out: {len(skipped)} folders, e.g. {skipped[0]['sequence']}: {skipped[0]['reason']}" if skipped else "") + ")")
    return seqs, skipped


def skipped_outfits(skipped: Iterable[dict]) -> dict[str, int]:
    """``{outfit prefix: folders}`` of the folders :func:`scan_raw` left out for their outfit."""
    return dict(sorted(Counter(s["outfit"] for s in skipped if s.get("outfit")).items()))


def _outfit_summary(counts: Mapping[str, int]) -> str:
    n = sum(counts.values())
    return (f"left out {n} sequence folder{'s' if n != 1 else ''} of other outfits ("
            + ", ".join(f"{k} {v}" for k, v in counts.items()) + "); --outfit-map NAME=OUTFIT maps them")


def _finite(a: np.ndarray, what: str) -> None:
    if not np.isfinite(a).all():
        raise _fail(f"{what} contains NaN or infinity")


def load_minimal_bodies(data: str, subjects: Iterable[str]) -> dict[str, np.ndarray]:
    """``{subject: (V, 3) float64}`` from ``minimal_body_shape/<s>/<s>_minimal.npy``; checks
    shapes, finiteness and one vertex count for all."""
    base = os.path.join(os.fspath(data), "minimal_body_shape")
    if not os.path.isdir(base):
        raise _fail(f"{data}: missing folder minimal_body_shape/ (expected minimal_body_shape/<subject>/<subject>_minimal.npy)")
    out: dict[str, np.ndarray] = {}
    V = None
    for s in subjects:
        p = os.path.join(base, s, f"{s}_minimal.npy")
        if not os.path.isfile(p):
            raise _fail(f"{p}: missing minimal body of subject {s}")
        v = _load_npy(p)
        if v.ndim != 2 or v.shape[1] != 3:
            raise _fail(f"{p}: minimal body has shape {v.shape}, expected (V, 3)")
        _finite(v, p)
        if V is not None and v.shape[0] != V:
            first = next(iter(out))
            raise _fail(f"{p}: vertex count mismatch: {v.shape[0]} vertices, the minimal body of {first} has {V}")
        V = v.shape[0]
        out[s] = v.astype(np.float64)
    return out


def read_frame(path: str, n_vertices: int | None = None, subject: str | None = None):
    """``(pose (72,) float64, v_cano (V, 3) float64)`` of one raw frame file, checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise _fail(f"{path}: missing key {', '.join(missing)} (the file has: {', '.join(sorted(z.files)) or 'nothing'})")
            pose = np.asarray(z["pose"], dtype=np.float64)
            v = np.asarray(z["v_cano"], dtype=np.float64)
    except CapeDataError:
        raise
    except Exception as exc:  # BadZipFile, object arrays, truncated files
        raise _fail(f"{path}: not a readable frame file ({type(exc).__name__}: {exc})") from exc
    if pose.size != 72:
        raise _fail(f"{path}: pose has {pose.size} values, expected 72 (SMPL axis-angle)")
    pose = pose.reshape(72)
    if v.ndim != 2 or v.shape[1] != 3:
        raise _fail(f"{path}: v_cano has shape {v.shape}, expected (V, 3)")
    if n_vertices is not None and v.shape[0] != n_vertices:
        who = f"the minimal body of {subject}" if subject else "the dataset"
        raise _fail(f"{path}: vertex count mismatch: v_cano has {v.shape[0]} vertices, {who} has {n_vertices}")
    _finite(pose, f"{path}: pose")
    _finite(v, f"{path}: v_cano")
    return pose, v


def probe_frame(path: str, n_vertices: int | None = None, subject: str | None = None) -> str | None:
    """The defect of a raw frame file found without reading its vertices, or None: not a zip
    (truncated, not written to the end), a missing key, unexpected shapes or dtypes, a vertex
    count other than the subject's, a non-finite pose. (What it cannot see, e.g. a NaN vertex or a
    damaged compressed member, :func:`read_frame` finds while converting.)"""
    try:
        with zipfile.ZipFile(path) as zf:
            members = {n[:-4] if n.endswith(".npy") else n: n for n in zf.namelist()}
            missing = [k for k in FRAME_KEYS if k not in members]
            if missing:
                return f"missing key {', '.join(missing)} (the file has: {', '.join(sorted(members)) or 'nothing'})"
            with zf.open(members["pose"]) as fh:
                pose = np.lib.format.read_array(fh, allow_pickle=False)
            with zf.open(members["v_cano"]) as fh:
                shape, _, dtype = npy_header(fh)
    except Exception as exc:  # BadZipFile, truncated headers, object arrays
        return f"not a readable frame file ({type(exc).__name__}: {exc})"
    if pose.dtype.kind not in "fiu" or pose.size != 72:
        return f"pose has {pose.size} values of type {pose.dtype}, expected 72 (SMPL axis-angle)"
    if not np.isfinite(pose).all():
        return "pose contains NaN or infinity"
    if dtype.kind not in "fiu" or len(shape) != 2 or shape[1] != 3:
        return f"v_cano has shape {shape} ({dtype}), expected (V, 3) numbers"
    if n_vertices is not None and shape[0] != n_vertices:
        who = f"the minimal body of {subject}" if subject else "the dataset"
        return f"vertex count mismatch: v_cano has {shape[0]} vertices, {who} has {n_vertices}"
    return None


def rodrigues_flat(pose: np.ndarray) -> np.ndarray:
    """(T, 72) SMPL axis-angle → (T, 216) float64: the 24 rotation matrices, row-major."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1, 72)
    return smpl_pose_to_rotmats(p, np.eye(3)).reshape(len(p), 216)


# ======================================================================== splits
def split_sequences(names: Seq[str], test_sequences=None, test_subjects=None, test_fraction: float = 0.1,
                    seed: int = 0, aliases: Mapping[str, Seq[str]] | None = None) -> tuple[list[str], list[str], dict]:
    """Split sequence ids (``"<subject>/<folder>"``) into train and test, never a frame apart.

    Args:
        names: sequence ids.
        test_sequences: glob patterns; a sequence goes to test when one matches its id, or one of
            its ``aliases`` (default: the folder name and the motion name after the outfit).
        test_subjects: subjects whose every sequence goes to test.
        test_fraction, seed: used when neither list is given: the ``round(fraction × n)`` ids
            (at least 1 when fraction > 0 and n ≥ 2) of lowest SHA-256(``"<seed>:<id>"``).
    Returns:
        ``(train ids, test ids, split description for meta.json)``, ids in input order.
    """
    names = list(names)
    if aliases is None:
        aliases = {}
        for n in names:
            folder = n.split("/", 1)[-1]
            aliases[n] = [folder, folder.partition("_")[2]]
    pats = _csv(test_sequences) or []
    subs = _csv(test_subjects) or []
    if pats or subs:
        subjects = sorted({n.split("/", 1)[0] for n in names})
        bad = [s for s in subs if s not in subjects]
        if bad:
            raise _fail(f"test subject {', '.join(bad)} not among the converted subjects ({', '.join(subjects)})")
        test = set()
        for p in pats:
            hit = [n for n in names if fnmatch.fnmatchcase(n, p) or any(fnmatch.fnmatchcase(a, p) for a in aliases.get(n, ()))]
            if not hit:
                raise _fail(f"test sequence {p!r} matches no sequence (ids look like {names[0]!r}; a folder or motion name or a glob also works)")
            test.update(hit)
        test.update(n for n in names if n.split("/", 1)[0] in subs)
        desc = {"method": "given", "test_sequences": pats, "test_subjects": subs}
    else:
        if not 0.0 <= float(test_fraction) < 1.0:
            raise _fail(f"test fraction {test_fraction} is not in [0, 1)")
        n = len(names)
        k = int(round(float(test_fraction) * n))
        if test_fraction > 0 and n >= 2:
            k = min(max(k, 1), n - 1)
        else:
            k = 0
        ranked = sorted(names, key=lambda s: hashlib.sha256(f"{seed}:{s}".encode()).hexdigest())
        test = set(ranked[:k])
        desc = {"method": "seeded", "seed": int(seed), "test_fraction": float(test_fraction)}
    train = [n for n in names if n not in test]
    if not train:
        raise _fail("the split leaves no training sequence (every sequence matched the test selection)")
    return train, [n for n in names if n in test], desc


SPLITS = ("official", "random", "given")


@dataclass
class RawPlan:
    """What a raw conversion takes: the sequences of each phase and what it leaves out."""

    train: list[RawSequence]
    test: list[RawSequence]
    skipped: list[dict]  # {"sequence", "reason"[, "outfit"]}
    split: dict  # the split's description for meta.json
    gender: str  # male, female or all
    genders: dict[str, str | None]  # gender of every subject found
    genders_source: str
    outfits_skipped: dict[str, int]  # {outfit prefix: folders} of the gender's subjects left out for their outfit

    @property
    def subjects(self) -> list[str]:
        return sorted({s.subject for s in self.train + self.test})


def _split_mode(split, test_sequences, test_subjects) -> str:
    given = bool(_csv(test_sequences) or _csv(test_subjects))
    if split is None:
        return "given" if given else "official"
    split = str(split).lower()
    if split not in SPLITS:
        raise _fail(f"unknown split {split!r} (official, random; test lists choose the test set themselves)")
    if given and split != "given":
        raise _fail(f"--test-sequences/--test-subjects choose the test set themselves: leave out --split {split}")
    if split == "given" and not given:
        raise _fail("split given: name the test set with --test-sequences or --test-subjects")
    return split


def plan_raw(data: str, *, subjects=None, gender=None, split=None, test_sequences=None, test_subjects=None,
             test_fraction: float = 0.1, seed: int = 0, outfit_map=None, drop: int = DROP_FRAMES,
             log: Callable[[str], None] | None = None) -> RawPlan:
    """Scan a raw release and choose the sequences of each phase.

    Args:
        split: ``"official"`` (the default without test lists): :func:`official_phase` for every
            folder; ``"random"``: the seeded split by sequence of :func:`split_sequences`; with
            ``test_sequences``/``test_subjects`` the split is ``"given"`` by them.
        gender: ``"male"``, ``"female"`` or ``"all"``; default ``"male"`` for the official split
            (the official packing script's default; each gender is a dataset of its own there) and
            ``"all"`` otherwise. A subject's gender is read from ``misc/subj_genders.pkl`` (see
            :func:`load_subject_genders`), else from the official subject lists; subjects of
            unknown gender are left out of a male or female conversion.
        subjects, outfit_map, drop: see :func:`scan_raw`; test_fraction, seed: see :func:`split_sequences`.
    """
    data = os.fspath(data)
    seqs, skipped = scan_raw(data, subjects, outfit_map, drop)
    mode = _split_mode(split, test_sequences, test_subjects)
    gender = (("male" if mode == "official" else "all") if gender in (None, "") else str(gender).lower())
    if gender not in GENDERS + ("all",):
        raise _fail(f"unknown gender {gender!r} (male, female or all)")
    found = sorted({s.subject for s in seqs})
    gpath = os.path.join(data, MISC_GENDERS)
    pkl = load_subject_genders(gpath) if os.path.isfile(gpath) else None
    genders = {s: (pkl.get(s) if pkl is not None and s in pkl else official_gender(s)) for s in found}
    source = (f"{MISC_GENDERS}" + ("" if all(s in pkl for s in found) else ", else the official subject lists")
              if pkl is not None else "the official subject lists (no misc/subj_genders.pkl)")
    if mode == "official" and pkl is not None:
        for s in found:
            if official_gender(s) and s in pkl and pkl[s] != official_gender(s):
                raise _fail(f"{gpath}: subject {s} is {pkl[s]}, but the official {official_gender(s)} protocol lists it; "
                            f"is this the release's gender list?")
    if gender != "all":
        keep = [s for s in seqs if genders[s.subject] == gender]
        for s in seqs:
            if genders[s.subject] != gender:
                g = genders[s.subject]
                skipped.append({"sequence": s.name, "reason": f"subject {s.subject} is {g}" if g else
                                f"gender of subject {s.subject} unknown (not in {MISC_GENDERS})"})
        if not keep:
            raise _fail(f"{data}: no {gender} subject among {', '.join(found)} (genders from {source}); "
                        f"--gender female, male or all chooses")
        seqs = keep
    if mode == "official":
        phase = {}
        for s in seqs:
            ph, why = official_phase(s.subject, s.motion)
            if ph is None:
                skipped.append({"sequence": s.name, "reason": why})
            else:
                phase[s.name] = ph
        train = [s for s in seqs if phase.get(s.name) == "train"]
        test = [s for s in seqs if phase.get(s.name) == "test"]
        if not train:
            raise _fail(f"{data}: the official {gender} protocol ({OFFICIAL_SOURCE}) selects no training sequence here "
                        f"(subjects {', '.join(sorted({s.subject for s in seqs}))}); --split random converts any release")
        desc = {"method": "official", "gender": gender, "source": OFFICIAL_SOURCE,
                "excluded_motions": sorted(OFFICIAL_EXCLUDED_MOTIONS),
                "subjects": {g: list(OFFICIAL_SUBJECTS[g]) for g in (GENDERS if gender == "all" else (gender,))}}
    else:
        names = [s.name for s in seqs]
        tr, te, desc = split_sequences(names, test_sequences, test_subjects,
                                       test_fraction if mode == "random" else 0.0, seed,
                                       {s.name: [s.folder, s.motion] for s in seqs})
        desc = dict(desc, gender=gender)
        by = {s.name: s for s in seqs}
        train, test = [by[n] for n in tr], [by[n] for n in te]
    scope = [e for e in skipped if gender == "all" or genders.get(e["sequence"].split("/", 1)[0]) == gender]
    plan = RawPlan(train, test, skipped, desc, gender, genders, source, skipped_outfits(scope))
    if log:
        if plan.outfits_skipped:
            log(_outfit_summary(plan.outfits_skipped))
        left = len(skipped) - sum(plan.outfits_skipped.values())
        log(f"{desc['method']} split, gender {gender}: {len(train)} train and {len(test)} test sequences of "
            f"{len(plan.subjects)} subjects" + (f"; {left} other folders left out (meta.json 'skipped')" if left else ""))
        if not test:
            log("the split has no test sequence")
    return plan


# ======================================================================== meshes
def _read_obj(path: str):
    verts, faces = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for ln, line in enumerate(fh, 1):
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                if len(tok) < 4:
                    raise _fail(f"{path}:{ln}: vertex line with fewer than 3 coordinates")
                verts.append(tok[1:4])
            elif tok[0] == "f":
                try:
                    idx = [int(t.split("/")[0]) for t in tok[1:]]
                except ValueError as exc:
                    raise _fail(f"{path}:{ln}: unreadable face line") from exc
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                if len(idx) < 3:
                    raise _fail(f"{path}:{ln}: face with fewer than 3 vertices")
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    V = np.array(verts, dtype=np.float64).reshape(-1, 3)
    F = np.array(faces, dtype=np.int64).reshape(-1, 3)
    return V, F


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: str):
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise _fail(f"{path}: not a PLY file")
        fmt, elements = None, []
        while True:
            line = fh.readline()
            if not line:
                raise _fail(f"{path}: PLY header without end_header")
            tok = line.decode("ascii", "replace").split()
            if not tok:
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append((tok[1], int(tok[2]), []))
            elif tok[0] == "property" and elements:
                try:
                    if tok[1] == "list":
                        elements[-1][2].append((tok[4], (_PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]])))
                    else:
                        elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
                except (KeyError, IndexError) as exc:
                    raise _fail(f"{path}: unsupported PLY property line {line.strip()!r}") from exc
            elif tok[0] == "end_header":
                break
        body = fh.read()
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail(f"{path}: unsupported PLY format {fmt!r}")
    verts = faces = None
    if fmt == "ascii":
        vals = body.split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = {}
                for pname, ptype in props:
                    if isinstance(ptype, tuple):
                        n = int(vals[pos]); pos += 1
                        row[pname] = [int(x) for x in vals[pos:pos + n]]; pos += n
                    else:
                        row[pname] = float(vals[pos]); pos += 1
                rows.append(row)
            if name == "vertex":
                verts = np.array([[r["x"], r["y"], r["z"]] for r in rows], dtype=np.float64).reshape(-1, 3)
            elif name == "face":
                key = next((p for p, t in props if isinstance(t, tuple)), None)
                faces = [r[key] for r in rows] if key else []
    else:
        end = "<" if fmt == "binary_little_endian" else ">"
        pos = 0
        for name, count, props in elements:
            if all(not isinstance(t, tuple) for _, t in props):
                dt = np.dtype([(p, end + t) for p, t in props])
                arr = np.frombuffer(body, dt, count, pos)
                pos += dt.itemsize * count
                if name == "vertex":
                    verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
                continue
            # elements with list properties: walk the rows
            rows = []
            for _ in range(count):
                row = {}
                for pname, ptype in props:
                    if isinstance(ptype, tuple):
                        ct, it = np.dtype(end + ptype[0]), np.dtype(end + ptype[1])
                        n = int(np.frombuffer(body, ct, 1, pos)[0]); pos += ct.itemsize
                        row[pname] = np.frombuffer(body, it, n, pos).astype(np.int64).tolist(); pos += it.itemsize * n
                    else:
                        pos += np.dtype(ptype).itemsize
                rows.append(row)
            if name == "face":
                key = next((p for p, t in props if isinstance(t, tuple)), None)
                faces = [r[key] for r in rows] if key else []
    tris = []
    for idx in faces or []:
        tris.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return verts, (np.array(tris, dtype=np.int64).reshape(-1, 3) if faces is not None else None)


def read_mesh(path: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(vertices (V, 3) float64 or None, faces (F, 3) int64 or None)`` of a mesh or array file.

    ``.obj`` and ``.ply`` (ascii or binary) are read by small parsers here that keep the file's
    vertex order (polygons are fan-triangulated). ``.npy``: an integer (F, 3) array is a face
    list, a float (V, 3) array a vertex array. ``.npz``: keys ``faces``/``f`` and
    ``vertices``/``v_template``/``v``. Other formats go through trimesh with processing off.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise _fail(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".obj":
            return _read_obj(path)
        if ext == ".ply":
            return _read_ply(path)
        if ext == ".npy":
            a = np.load(path, allow_pickle=False)
            if a.ndim != 2 or a.shape[1] != 3:
                raise _fail(f"{path}: array has shape {a.shape}, expected (F, 3) faces or (V, 3) vertices")
            if a.dtype.kind in "iu":
                return None, a.astype(np.int64)
            return a.astype(np.float64), None
        if ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                f = next((z[k] for k in ("faces", "f") if k in z.files), None)
                v = next((z[k] for k in ("vertices", "v_template", "v") if k in z.files), None)
            return (None if v is None else np.asarray(v, np.float64)), (None if f is None else np.asarray(f).astype(np.int64))
    except CapeDataError:
        raise
    except Exception as exc:
        raise _fail(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
    try:
        import trimesh
    except ImportError as exc:
        raise _fail(f"{path}: unsupported mesh format {ext!r} (use .obj, .ply, .npy or .npz)") from exc
    try:
        m = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:
        raise _fail(f"{path}: unreadable mesh ({type(exc).__name__}: {exc})") from exc
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _check_faces(faces, n_vertices: int, where: str) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise _fail(f"{where}: faces have shape {f.shape}, expected (F, 3) triangles")
    if f.dtype.kind == "f":
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise _fail(f"{where}: face indices are not integers")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_vertices:
        raise _fail(f"{where}: face index {int(f.min()) if f.min() < 0 else int(f.max())} outside the {n_vertices} vertices "
                    f"of the dataset (the triangle list must use the dataset's vertex order, 0-based)")
    return f


def load_faces(path: str, n_vertices: int | None = None) -> np.ndarray:
    """(F, 3) int64 triangle list from the user's file; when the file also has vertices their
    count must be the dataset's (it is the same vertex order)."""
    verts, faces = read_mesh(path)
    if faces is None:
        raise _fail(f"{path}: no faces in the file")
    if n_vertices is None:
        n_vertices = int(faces.max()) + 1 if verts is None else len(verts)
    if verts is not None and len(verts) != n_vertices:
        raise _fail(f"{path}: vertex count mismatch: the mesh has {len(verts)} vertices, the dataset {n_vertices} "
                    f"(give a mesh in the dataset's vertex order, e.g. the SMPL template)")
    return _check_faces(faces, n_vertices, path)


# ======================================================================== SMPL model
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
        raise _fail(f"{path}: the pickle refers to {exc}, which an SMPL model does not hold; not loading it "
                    f"(convert the model to .npz with the keys J_regressor, weights, kintree_table, v_template, f)") from exc
    except Exception as exc:
        raise _fail(f"{path}: unreadable pickle ({type(exc).__name__}: {exc}); convert the model to .npz") from exc
    if not isinstance(obj, dict):
        raise _fail(f"{path}: the pickle holds a {type(obj).__name__}, not an SMPL model dict")
    return obj


def _as_array(value, key: str, path: str) -> np.ndarray:
    if isinstance(value, _ChumpyStub):
        st = getattr(value, "_state", None)
        x = st.get("x") if isinstance(st, dict) else None
        if isinstance(x, np.ndarray) and x.dtype.kind in "biuf":
            return x
        raise _fail(f"{path}: {key} is a chumpy expression ({value._chumpy_class}) that needs chumpy to evaluate; "
                    f"convert the model to .npz where chumpy is installed, e.g. "
                    f"np.savez(out, **{{k: np.array(v) for k, v in model.items() if k in ('J_regressor','weights','kintree_table','v_template','f')}}) "
                    f"with J_regressor as a dense array")
    if hasattr(value, "toarray") and not isinstance(value, np.ndarray):
        return np.asarray(value.toarray())
    a = np.asarray(value)
    if a.dtype.kind not in "biuf":
        raise _fail(f"{path}: {key} is not a numeric array ({a.dtype})")
    return a


def load_smpl_model(path: str) -> SmplModel:
    """Read a user's SMPL model (``.npz`` or ``.pkl``, standard SMPL keys).

    Needs ``J_regressor`` (24, V) (dense, or scipy sparse in a pickle), ``weights`` (V, 24),
    ``kintree_table`` (2, 24) (or ``parents`` (24,)); ``v_template`` (V, 3) and ``f`` (F, 3) are
    used when present. The tree must be SMPL's 24-joint tree.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise _fail(f"{path}: no such file (the SMPL model, e.g. SMPL_NEUTRAL.npz or basicModel_neutral_lbs_10_207_0_v1.0.0.pkl)")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".pkl":
        d = _load_pickle(path)
    elif ext == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except ValueError as exc:
            raise _fail(f"{path}: holds object arrays ({exc}); re-save it with plain arrays (J_regressor dense)") from exc
        except Exception as exc:
            raise _fail(f"{path}: not a readable npz file ({type(exc).__name__}: {exc})") from exc
    else:
        raise _fail(f"{path}: unsupported SMPL model file {ext!r} (use .npz or .pkl)")

    def get(*keys):
        for k in keys:
            if k in d and d[k] is not None:
                return _as_array(d[k], k, path)
        return None

    W, Jr = get("weights", "lbs_weights"), get("J_regressor")
    kt, par = get("kintree_table"), get("parents")
    missing = [k for k, v in (("J_regressor", Jr), ("weights", W), ("kintree_table", kt if kt is not None else par)) if v is None]
    if missing:
        raise _fail(f"{path}: missing key {', '.join(missing)} (the file has: {', '.join(sorted(map(str, d))) or 'nothing'})")
    W = np.asarray(W, np.float64)
    Jr = np.asarray(Jr, np.float64)
    if W.ndim != 2 or W.shape[1] != 24:
        raise _fail(f"{path}: weights have shape {W.shape}; expected (V, 24): the 24-joint SMPL model (not SMPL+H/SMPL-X)")
    V = W.shape[0]
    if Jr.shape != (24, V):
        raise _fail(f"{path}: J_regressor has shape {Jr.shape}, expected (24, {V})")
    if kt is not None:
        kt = np.asarray(kt).astype(np.int64)
        if kt.shape != (2, 24):
            raise _fail(f"{path}: kintree_table has shape {kt.shape}, expected (2, 24)")
        parents = np.full(24, -1, np.int64)
        for p, j in zip(kt[0], kt[1]):
            if not 0 <= j < 24:
                raise _fail(f"{path}: kintree_table names joint {j}")
            parents[j] = p if 0 <= p < 24 else -1
    else:
        parents = np.asarray(par).astype(np.int64).reshape(-1)
        parents = np.where((parents >= 0) & (parents < 24), parents, -1)
    if tuple(parents.tolist()) != SMPL_PARENTS:
        raise _fail(f"{path}: the kinematic tree is not SMPL's 24-joint tree (parents {parents.tolist()})")
    for name, a in (("weights", W), ("J_regressor", Jr)):
        _finite(a, f"{path}: {name}")
    if (W < -1e-6).any():
        raise _fail(f"{path}: negative skinning weights")
    W = np.clip(W, 0.0, None)
    s = W.sum(1, keepdims=True)
    if (s <= 0).any():
        raise _fail(f"{path}: a vertex has no skinning weight")
    vt, f = get("v_template"), get("f", "faces")
    if vt is not None:
        vt = np.asarray(vt, np.float64)
        if vt.shape != (V, 3):
            raise _fail(f"{path}: v_template has shape {vt.shape}, expected ({V}, 3)")
        _finite(vt, f"{path}: v_template")
    if f is not None:
        f = _check_faces(f, V, f"{path}: f")
    return SmplModel(path, W / s, Jr, parents, vt, f)


def build_body(vertices: np.ndarray, faces: np.ndarray, model: SmplModel, where: str = "body") -> Body:
    """A :class:`Body` in the SMPL frame: the given rest vertices and faces, SMPL's joints
    regressed from the vertices by the model's ``J_regressor``, the model's weights."""
    v = np.asarray(vertices, np.float64)
    if v.shape != (model.n_vertices, 3):
        raise _fail(f"{where}: vertex count mismatch: the template has {len(v)} vertices, the SMPL model {model.path} {model.n_vertices}")
    body = Body(vertices=v, faces=_check_faces(faces, len(v), where), joints=model.J_regressor @ v,
                parents=np.array(SMPL_PARENTS, np.int64), joint_names=tuple(SMPL_JOINT_NAMES),
                weights=model.weights.copy(), smpl_to_body=np.eye(3))
    try:
        body.validate(where)
    except ValueError as exc:
        raise _fail(str(exc)) from exc
    return body


def _raw_source(seq: RawSequence, minimal: np.ndarray, late: dict | None = None, chunk: int = _CHUNK) -> SequenceSource:
    """Streams a sequence's frames; a frame :func:`read_frame` rejects raises, or, with ``late``
    given, is recorded there (``{path: reason}``) and written as zeros (the caller rewrites
    the phase without it)."""
    def chunks():
        for a in range(0, seq.n_frames, chunk):
            files = seq.files[a:a + chunk]
            pose = np.zeros((len(files), 72))
            disp = np.zeros((len(files),) + minimal.shape, np.float32)
            for i, f in enumerate(files):
                try:
                    p, v = read_frame(f, len(minimal), seq.subject)
                except CapeDataError as exc:
                    if late is None:
                        raise
                    late[f] = _reason(f, exc)
                    continue
                pose[i] = p
                disp[i] = v - minimal
            yield pose, rodrigues_flat(pose), disp
    return SequenceSource(seq.name, seq.n_frames, seq.outfit, chunks, seq.info)


def _reason(path: str, exc: Exception) -> str:
    msg = str(exc)
    return msg[len(path) + 2:] if msg.startswith(f"{path}: ") else msg


def _fraction(value) -> float:
    """A fraction from 0.01, "0.01" or "1%"."""
    try:
        text = str(value).strip()
        f = float(text[:-1]) / 100.0 if text.endswith("%") else float(text)
    except ValueError as exc:
        raise _fail(f"max bad frames {value!r} is not a fraction (e.g. 0.01 or 1%)") from exc
    if not 0.0 <= f <= 1.0:
        raise _fail(f"max bad frames {value!r} is not a fraction in [0, 1]")
    return f


def _check_bad(bad: Mapping[str, str], total: int, max_bad: float) -> None:
    """Fail when more than ``max_bad`` of the ``total`` frames are bad; names the first bad frame."""
    if bad and len(bad) > max_bad * total:
        first, why = next(iter(bad.items()))
        raise _fail(f"{len(bad)} of {total} frames ({100 * len(bad) / max(total, 1):.3g} %) are unreadable or corrupt, "
                    f"more than --max-bad-frames {max_bad:g} ({100 * max_bad:g} %) skips; the first: {first}: {why}"
                    + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""))


def _bad_record(bad: Mapping[str, str], total: int, max_bad: float, data: str) -> dict:
    return {"count": len(bad), "of_frames": int(total), "max_fraction": float(max_bad),
            "files": [{"file": os.path.relpath(p, data), "reason": r} for p, r in bad.items()]}


def _drop_bad(seqs: list[RawSequence], bad: Mapping[str, str]) -> tuple[list[RawSequence], list[dict]]:
    """The sequences without their bad frames, and ``skipped`` entries for those left empty."""
    kept, gone = [], []
    for s in seqs:
        keep = [i for i, f in enumerate(s.files) if f not in bad]
        if len(keep) == len(s.files):
            kept.append(s)
        elif keep:
            kept.append(replace(s, files=[s.files[i] for i in keep], frames=[s.frames[i] for i in keep],
                                n_bad=s.n_bad + len(s.files) - len(keep)))
        else:
            gone.append({"sequence": s.name, "reason": "every frame unreadable or corrupt"})
    return kept, gone


# ======================================================================== conversion helpers
def _stat_digest(paths: Iterable[str]) -> str:
    h = hashlib.sha256()
    for p in paths:
        try:
            st = os.stat(p)
            h.update(f"{os.path.abspath(p)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p}\0missing\n".encode())
    return h.hexdigest()


def _outputs_present(out: str) -> bool:
    names = ["meta.json", BODY_FILE] + [f"{ph}_{a}.npy" for ph in PHASES for a in ("disp", "pose", "rot", "clo_label", "seq")]
    return all(os.path.isfile(os.path.join(out, n)) for n in names)


def _reusable(out: str, fingerprint: str) -> dict | None:
    mp = os.path.join(out, "meta.json")
    if not (os.path.isfile(mp) and _outputs_present(out)):
        return None
    try:
        with open(mp) as fh:
            meta = json.load(fh)
    except (OSError, ValueError):
        return None
    rec = meta.get("clothing_vertices")
    if rec and not os.path.isfile(os.path.join(out, rec["file"])):
        return None
    return meta if meta.get("conversion", {}).get("fingerprint") == fingerprint else None


def _commit(tmp: str, out: str) -> None:
    names = os.listdir(tmp)
    for name in sorted(names, key=lambda n: n == "meta.json"):  # meta.json last
        os.replace(os.path.join(tmp, name), os.path.join(out, name))
    os.rmdir(tmp)
    stale = os.path.join(out, CLOTHING_FILE)
    if CLOTHING_FILE not in names and os.path.isfile(stale):
        os.remove(stale)  # a previous conversion's; the new meta.json records none


def _check_out(data: str, out: str) -> None:
    out = os.fspath(out)
    if os.path.realpath(out) == os.path.realpath(data):
        raise _fail(f"{out}: the output folder must not be the data folder")
    if os.path.exists(out) and not os.path.isdir(out):
        raise _fail(f"{out}: exists and is not a folder")


def _prepare_out(data: str, out: str) -> str:
    out = os.fspath(out)
    _check_out(data, out)
    os.makedirs(out, exist_ok=True)
    tmp = os.path.join(out, _PARTIAL)
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    return tmp


def _template_vertices(template, model: SmplModel, minimal: dict[str, np.ndarray] | None):
    """``(vertices, faces from the template file or None, description)``."""
    if template in (None, "mean", "mean-minimal"):
        if not minimal:
            raise _fail("no minimal bodies to average for the template; give --template smpl or a mesh file")
        return np.mean(np.stack(list(minimal.values())), 0), None, "mean minimal body of the converted subjects"
    if template == "smpl":
        if model.v_template is None:
            raise _fail(f"{model.path}: no v_template for --template smpl; give --template PATH (.obj/.ply/.npy)")
        return model.v_template, None, f"v_template of {os.path.basename(model.path)}"
    verts, faces = read_mesh(template)
    if verts is None:
        raise _fail(f"{template}: no vertices in the template file")
    _finite(verts, f"{template}: template vertices")
    return verts, faces, os.path.abspath(template)


def _misc_faces(data: str, V: int) -> tuple[np.ndarray, str] | None:
    """The release's own triangle list ``misc/smpl_tris.npy`` (F, 3), when it is there."""
    p = os.path.join(os.fspath(data), MISC_FACES)
    if not os.path.isfile(p):
        return None
    try:
        f = np.load(p, allow_pickle=False)
    except Exception as exc:
        raise _fail(f"{p}: not a readable .npy file ({type(exc).__name__}: {exc})") from exc
    return _check_faces(f, V, p), os.path.abspath(p)


def _resolve_faces(faces, tmpl_faces, model: SmplModel, V: int, data: str | None = None):
    """The triangle list, first found of: the user's ``faces``, the template file's, the
    release's ``misc/smpl_tris.npy``, the SMPL model's ``f``."""
    if faces is not None:
        if isinstance(faces, (str, os.PathLike)):
            return load_faces(os.fspath(faces), V), os.path.abspath(os.fspath(faces))
        return _check_faces(faces, V, "faces"), "array"
    if tmpl_faces is not None:
        return _check_faces(tmpl_faces, V, "template faces"), "template file"
    misc = _misc_faces(data, V) if data else None
    if misc is not None:
        return misc
    if model.faces is not None:
        return model.faces, f"f of {os.path.basename(model.path)}"
    raise _fail("no triangle list: give --faces PATH (.obj/.ply/.npy of a mesh in the dataset's vertex order, "
                "e.g. the SMPL template; the release's misc/smpl_tris.npy is used when present) or an SMPL model file with f")


def _load_npy(path: str) -> np.ndarray:
    """An .npy file of the user's (no pickle), or a one-line error naming it."""
    try:
        return np.load(path, allow_pickle=False)
    except Exception as exc:
        raise _fail(f"{path}: not a readable .npy file ({type(exc).__name__}: {exc})") from exc


def load_clothing_vertices(path: str, n_vertices: int) -> np.ndarray:
    """(K,) sorted unique int32 vertex indices from a clothing-vertex file: an integer index array
    (the official ``clothing_verts_idx.npy``) or a (V,) boolean mask."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise _fail(f"{path}: no such file (the clothing-vertex index file, e.g. qianlim/CAPE's data/clothing_verts_idx.npy)")
    a = _load_npy(path)
    a = np.asarray(a).reshape(-1) if a.ndim == 2 and 1 in a.shape else np.asarray(a)
    if a.dtype == bool:
        if a.shape != (n_vertices,):
            raise _fail(f"{path}: a vertex mask of shape {a.shape}, expected ({n_vertices},)")
        idx = np.flatnonzero(a)
    elif a.dtype.kind in "iu" and a.ndim == 1:
        idx = np.unique(a.astype(np.int64))
    else:
        raise _fail(f"{path}: shape {a.shape} {a.dtype}, expected (K,) integer vertex indices or a ({n_vertices},) bool mask")
    if len(idx) == 0 or idx[0] < 0 or idx[-1] >= n_vertices:
        raise _fail(f"{path}: vertex indices outside the {n_vertices} vertices of the dataset (or none)")
    return idx.astype(np.int32)


def _clothing_source(clothing_verts, data: str):
    if clothing_verts:
        return os.path.abspath(os.fspath(clothing_verts))
    p = os.path.join(data, MISC_CLOTHING)
    return os.path.abspath(p) if os.path.isfile(p) else None


def _model(smpl_model) -> SmplModel:
    if smpl_model is None:
        raise _fail("an SMPL model is required (--smpl-model PATH to your SMPL_*.npz or .pkl): the body asset's "
                    "joints and skinning weights come from it")
    return smpl_model if isinstance(smpl_model, SmplModel) else load_smpl_model(os.fspath(smpl_model))


def _base_meta(V, faces, fps, layout, body_desc, faces_desc, model: SmplModel) -> dict:
    return {"source": "cape", "cape_layout": layout, "vertex_count": int(V), "topology_hash": topology_hash(faces),
            "outfits": list(OUTFITS), "fps": float(fps), "body": BODY_FILE, "frame": "smpl (Y up, facing +Z)",
            "template": body_desc, "faces_source": faces_desc, "smpl_model": os.path.basename(model.path)}


# ======================================================================== raw conversion
def convert_raw(data: str, out: str, *, faces=None, smpl_model=None, subjects=None, gender=None, split=None,
                test_sequences=None, test_subjects=None, test_fraction: float = 0.1, seed: int = 0, outfit_map=None,
                fps: float = DEFAULT_FPS, template=None, drop: int = DROP_FRAMES, max_bad_frames=MAX_BAD_FRAMES,
                clothing_verts=None, reuse: bool = True, log: Callable[[str], None] | None = None) -> dict:
    """Convert a raw CAPE release (see the module doc) into the packed layout in ``out``.

    The sequences come from :func:`plan_raw`. Every frame is checked (:func:`probe_frame`) before
    anything is written; unreadable or corrupt frames are skipped and counted (``meta.json``
    ``"bad_frames"``), and the conversion fails only when they are more than ``max_bad_frames``
    (a fraction, default 1 %) of the frames to convert. A frame found corrupt only while its
    vertices are read is skipped as well (the phases are written once more without it).

    Returns the meta written to ``out/meta.json``. Raises :class:`CapeDataError`.
    """
    data = os.fspath(data)
    _check_out(data, out)
    max_bad = _fraction(max_bad_frames)
    plan = plan_raw(data, subjects=subjects, gender=gender, split=split, test_sequences=test_sequences,
                    test_subjects=test_subjects, test_fraction=test_fraction, seed=seed, outfit_map=outfit_map,
                    drop=drop, log=log)
    subj = plan.subjects
    seqs = plan.train + plan.test
    min_paths = [os.path.join(data, "minimal_body_shape", s, f"{s}_minimal.npy") for s in subj]
    clo_src = _clothing_source(clothing_verts, data)
    side = [p for p in (faces, smpl_model, template, clo_src) if isinstance(p, (str, os.PathLike)) and os.path.isfile(p)]
    side += [os.path.join(data, m) for m in (MISC_FACES, MISC_GENDERS) if os.path.isfile(os.path.join(data, m))]
    args = {"layout": "raw", "data": os.path.abspath(data), "subjects": subj, "gender": plan.gender,
            "faces": os.path.abspath(faces) if isinstance(faces, (str, os.PathLike)) else None,
            "smpl_model": os.path.abspath(smpl_model) if isinstance(smpl_model, (str, os.PathLike)) else None,
            "split": plan.split, "outfit_map": parse_outfit_map(outfit_map), "fps": float(fps),
            "template": template if template in (None, "mean", "mean-minimal", "smpl") else os.path.abspath(template),
            "drop": int(drop), "max_bad_frames": max_bad, "clothing_verts": clo_src,
            "train": [s.name for s in plan.train], "test": [s.name for s in plan.test]}
    fingerprint = hashlib.sha256(json.dumps(args, sort_keys=True, default=str).encode()
                                 + _stat_digest([f for s in seqs for f in s.files] + min_paths + side).encode()).hexdigest()
    if reuse and not isinstance(faces, np.ndarray) and not isinstance(smpl_model, SmplModel):
        meta = _reusable(out, fingerprint)
        if meta is not None:
            if log:
                log(f"{out} is up to date ({meta['phases']['train']['frames']} train, {meta['phases']['test']['frames']} test frames)")
            return meta
    minimal = load_minimal_bodies(data, subj)
    V = next(iter(minimal.values())).shape[0]
    model = _model(smpl_model)
    if model.n_vertices != V:
        raise _fail(f"{model.path}: vertex count mismatch: the SMPL model has {model.n_vertices} vertices, the minimal bodies {V}")
    verts, tmpl_faces, body_desc = _template_vertices(template, model, minimal)
    F, faces_desc = _resolve_faces(faces, tmpl_faces, model, V, data)
    body = build_body(verts, F, model, "body")
    clothing = load_clothing_vertices(clo_src, V) if clo_src else None
    # every frame checked before anything is written (the official packing skips and lists
    # frames np.load cannot read, lib/prep_data.py; here any defect of a frame counts)
    total = sum(s.n_frames for s in seqs)
    bad: dict[str, str] = {}
    for k, s in enumerate(seqs):
        for f in s.files:
            why = probe_frame(f, V, s.subject)
            if why:
                bad[f] = why
        if log and ((k + 1) % 50 == 0 or k + 1 == len(seqs)):
            log(f"checked {k + 1}/{len(seqs)} sequences: {len(bad)} unreadable frames")
    _check_bad(bad, total, max_bad)
    tmp = _prepare_out(data, out)
    try:
        body.save(os.path.join(tmp, BODY_FILE))
        from cape_addon.core.npzio import save_npz
        save_npz(os.path.join(tmp, MINIMAL_FILE), {s: v.astype(np.float32) for s, v in minimal.items()})
        if clothing is not None:
            np.save(os.path.join(tmp, CLOTHING_FILE), clothing)
        for attempt in range(2):
            train, gone_tr = _drop_bad(plan.train, bad)
            test, gone_te = _drop_bad(plan.test, bad)
            if not train:
                raise _fail(f"{data}: no training frame is readable")
            if bad and log:
                log(f"skipping {len(bad)} unreadable or corrupt frames of {total} (meta.json 'bad_frames')")
            meta = _base_meta(V, F, fps, "raw", body_desc, faces_desc, model)
            meta.update({"subjects": subj, "gender": plan.gender, "genders": {s: plan.genders.get(s) for s in subj},
                         "genders_source": plan.genders_source, "sequences": [s.name for s in train + test],
                         "split": plan.split, "dropped_frames": int(drop), "skipped": plan.skipped + gone_tr + gone_te,
                         "skipped_outfits": plan.outfits_skipped, "outfit_map": parse_outfit_map(outfit_map),
                         "minimal_bodies": MINIMAL_FILE, "bad_frames": _bad_record(bad, total, max_bad, data),
                         "clothing_vertices": None if clothing is None else
                         {"file": CLOTHING_FILE, "count": int(len(clothing)), "source": clo_src},
                         "conversion": {"fingerprint": fingerprint, "data": os.path.abspath(data)}})
            late: dict[str, str] = {}
            phases = {"train": [_raw_source(s, minimal[s.subject], late) for s in train],
                      "test": [_raw_source(s, minimal[s.subject], late) for s in test]}
            meta = write_dataset(tmp, phases, meta, V, log)
            if not late:
                break
            if attempt:
                f, why = next(iter(late.items()))
                raise _fail(f"{f}: {why} (found while writing the dataset again; was the release changing?)")
            bad.update(late)
            _check_bad(bad, total, max_bad)
            if log:
                log(f"{len(late)} frames turned out corrupt while converting; writing the dataset again without them")
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


# ======================================================================== packed conversion
def pseudo_sequence_ids(pose: np.ndarray, clo_label: np.ndarray | None = None, pose_jump: float = 0.5) -> np.ndarray:
    """(N,) int32 pseudo-sequence ids of concatenated frames: a new id wherever some joint's
    local rotation changes by more than ``pose_jump`` radians between consecutive frames (at
    60 fps), or the outfit label changes."""
    p = np.asarray(pose, np.float64).reshape(-1, 72)
    n = len(p)
    if n == 0:
        return np.zeros(0, np.int32)
    cut = np.zeros(n, bool)
    for a in range(1, n, 4096):
        b = min(n, a + 4096)
        R = smpl_pose_to_rotmats(p[a - 1:b], np.eye(3))  # (t+1, 24, 3, 3)
        tr = np.einsum("tjik,tjik->tj", R[1:], R[:-1])  # trace(R_i^T R_{i-1})
        ang = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
        cut[a:b] = ang.max(1) > pose_jump
    if clo_label is not None:
        lab = np.argmax(np.asarray(clo_label), 1)
        cut[1:] |= lab[1:] != lab[:-1]
    return np.cumsum(cut).astype(np.int32)


#: the official packing's files next to the phase folders (lib/prep_data.py writes
#: <dataset>/<phase>/<phase>_{disp,pose,rot,clo_label}.npy, <dataset>/stats.txt and
#: <dataset>/broken_frames.txt)
STATS_FILE = "stats.txt"
BROKEN_FILE = "broken_frames.txt"
_SET_HEAD = re.compile(r"^-+\s*(\w+)\s+SET\s*-+$")
_STATS_SEQ = re.compile(r"^\s*(\d+)\s*-\s*(\d+):\s*(\S+)\s+(\S+)\s+(\S+),\s*(\d+)\s+frames\s*$")


def _phase_dir(data: str, phase: str) -> str:
    """``<data>/<phase>`` when it holds the phase's files (the official packing's layout), else ``<data>``."""
    sub = os.path.join(data, phase)
    return sub if os.path.isfile(os.path.join(sub, f"{phase}_disp.npy")) else data


def _sections(path: str):
    """(phase, line) of a file in sections headed ``-----------TRAIN SET-----------``."""
    phase = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            m = _SET_HEAD.match(line.strip())
            if m:
                phase = m.group(1).lower()
            elif phase:
                yield phase, line


def read_stats_txt(path: str) -> dict[str, list[dict]]:
    """The sequences of each phase that the official packing lists in ``stats.txt``: lines
    ``<first> - <last>: <subject> <motion> <outfit>, <n> frames`` (rows 1-based, inclusive) under
    each phase's header. Returns ``{phase: [{"subject", "motion", "outfit", "rows": (start, end)
    0-based, end exclusive, "frames"}]}``."""
    out: dict[str, list[dict]] = {}
    for phase, line in _sections(path):
        m = _STATS_SEQ.match(line)
        if m:
            a, b, subj, motion, outfit, n = m.groups()
            out.setdefault(phase, []).append({"subject": subj, "motion": motion, "outfit": outfit,
                                              "rows": (int(a) - 1, int(b)), "frames": int(n)})
    return out


def _read_broken(path: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for phase, line in _sections(path):
        if line.strip().endswith(".npz"):
            out.setdefault(phase, []).append(line.strip())
    return out


def _stats_ids(entries: list[dict], N: int, lab: np.ndarray):
    """``(ids (N,), names)`` from a phase's stats.txt entries, or the reason they do not fit the files."""
    ids = np.zeros(N, np.int32)
    names: list[str] = []
    at = 0
    for e in entries:
        a, b = e["rows"]
        if a != at or b - a != e["frames"] or b > N:
            return f"rows {a + 1} - {b} ({e['frames']} frames) do not follow row {at} within the {N} rows"
        if a == b:
            continue
        if e["outfit"] not in OUTFITS or (lab[a:b] != OUTFITS.index(e["outfit"])).any():
            return f"{e['subject']} {e['motion']}: outfit {e['outfit']} is not the rows' clo_label"
        ids[a:b] = len(names)
        names.append(f"{e['subject']}/{e['outfit']}_{e['motion']}")
        at = b
    if at != N:
        return f"lists {at} rows, the files have {N}"
    return ids, names


def _packed_source(name, disp, pose, a, b, outfit, info, where, chunk=1024) -> SequenceSource:
    def chunks():
        for s in range(a, b, chunk):
            e = min(b, s + chunk)
            d = np.asarray(disp[s:e], np.float32)
            if not np.isfinite(d).all():
                row = s + int(np.argwhere(~np.isfinite(d).reshape(e - s, -1).all(1))[0, 0])
                raise _fail(f"{where}: disp contains NaN or infinity (row {row})")
            yield pose[s:e], rodrigues_flat(pose[s:e]), d
    return SequenceSource(name, b - a, outfit, chunks, info)


def _load_packed_phase(data: str, phase: str, pose_jump: float, check_rot: bool, stats: list[dict] | None = None):
    base = _phase_dir(data, phase)
    paths = {k: os.path.join(base, f"{phase}_{k}.npy") for k in PACKED_ARRAYS + ("rot", "seq")}
    missing = [os.path.relpath(paths[k], data) for k in PACKED_ARRAYS if not os.path.isfile(paths[k])]
    if missing:
        raise _fail(f"{data}: missing {', '.join(missing)} (packed CAPE data has <phase>_disp/pose/rot/clo_label.npy for "
                    f"train and test, in <phase>/ folders as the official lib/prep_data.py writes them or directly in "
                    f"the folder; for the raw release leave out --packed)")

    def load(k, mmap=False):
        try:
            return np.load(paths[k], mmap_mode="r" if mmap else None, allow_pickle=False)
        except Exception as exc:
            raise _fail(f"{paths[k]}: not a readable .npy file ({type(exc).__name__}: {exc})") from exc

    disp = load("disp", True)
    pose = np.asarray(load("pose"), np.float64)
    clo = np.asarray(load("clo_label"), np.float64)
    N = len(pose)
    if disp.ndim != 3 or disp.shape[2] != 3:
        raise _fail(f"{paths['disp']}: shape {disp.shape}, expected (N, V, 3)")
    if pose.size != N * 72:
        raise _fail(f"{paths['pose']}: shape {pose.shape}, expected (N, 72)")
    pose = pose.reshape(N, 72)
    if clo.shape != (N, len(OUTFITS)):
        raise _fail(f"{paths['clo_label']}: shape {clo.shape}, expected ({N}, {len(OUTFITS)}) in the order {', '.join(OUTFITS)}")
    if len(disp) != N:
        raise _fail(f"{paths['disp']}: {len(disp)} rows, {os.path.basename(paths['pose'])} has {N}")
    _finite(pose, paths["pose"])
    _finite(clo, paths["clo_label"])
    if not (np.isin(clo, (0.0, 1.0)).all() and (clo.sum(1) == 1).all()):
        raise _fail(f"{paths['clo_label']}: rows are not one-hot")
    notes = {}
    if os.path.isfile(paths["rot"]):
        rot = load("rot", True)
        if rot.shape[0] != N or int(np.prod(rot.shape[1:])) != 216:
            raise _fail(f"{paths['rot']}: shape {rot.shape}, expected ({N}, 216)")
        bad_joints = np.zeros(24, bool)
        for a in range(0, N, 4096):
            r = np.asarray(rot[a:a + 4096], np.float64).reshape(-1, 24, 9)
            _finite(r, paths["rot"])
            diff = np.abs(r - rodrigues_flat(pose[a:a + 4096]).reshape(-1, 24, 9)).max(2)  # (t, 24)
            bad_joints |= (diff > 1e-3).any(0)
            cond = diff[:, list(CONDITION_JOINTS)]
            if check_rot and (cond > 1e-3).any():
                row, j = np.argwhere(cond > 1e-3)[0]
                raise _fail(f"{paths['rot']}: row {a + row} does not match rodrigues({os.path.basename(paths['pose'])}) at joint "
                            f"{SMPL_JOINT_NAMES[CONDITION_JOINTS[j]]} (max difference {cond.max():.3g}); pose and rot "
                            f"disagree, so the pose is not SMPL axis-angle as expected")
        if bad_joints.any():
            notes["rot_differs_from_pose_at"] = [SMPL_JOINT_NAMES[j] for j in np.flatnonzero(bad_joints)]
    names = None
    if os.path.isfile(paths["seq"]):
        ids = np.asarray(load("seq")).reshape(-1)
        if len(ids) != N or ids.dtype.kind not in "iu":
            raise _fail(f"{paths['seq']}: expected ({N},) integer sequence ids")
        how = "sidecar"
    else:
        got = _stats_ids(stats, N, np.argmax(clo, 1)) if stats else None
        if isinstance(got, tuple):
            (ids, names), how = got, "stats.txt"
        else:
            if isinstance(got, str):
                notes["stats_txt_ignored"] = got
            ids = pseudo_sequence_ids(pose, clo, pose_jump)
            how = "pseudo"
    return disp, pose, clo, ids, how, notes, paths, names


def convert_packed(data: str, out: str, *, faces=None, smpl_model=None, template="smpl", fps: float = DEFAULT_FPS,
                   pose_jump: float = 0.5, check_rot: bool = True, clothing_verts=None, reuse: bool = True,
                   log: Callable[[str], None] | None = None) -> dict:
    """Convert CAPE's packed training files (see the module doc) into the packed layout in ``out``,
    keeping their train/test split. Returns the meta written. Raises :class:`CapeDataError`."""
    data = os.fspath(data)
    if not os.path.isdir(data):
        raise _fail(f"{data}: no such folder")
    _check_out(data, out)
    files = [os.path.join(d, f"{ph}_{k}.npy") for ph in PHASES for d in (data, os.path.join(data, ph))
             for k in PACKED_ARRAYS + ("rot", "seq")]
    files += [os.path.join(data, n) for n in (STATS_FILE, BROKEN_FILE, MISC_FACES)]
    clo_src = _clothing_source(clothing_verts, data)
    side = [p for p in (faces, smpl_model, template, clo_src) if isinstance(p, (str, os.PathLike)) and os.path.isfile(p)]
    args = {"layout": "packed", "data": os.path.abspath(data), "fps": float(fps), "pose_jump": float(pose_jump),
            "template": template if template in (None, "mean", "mean-minimal", "smpl") else os.path.abspath(template),
            "faces": os.path.abspath(faces) if isinstance(faces, (str, os.PathLike)) else None, "check_rot": bool(check_rot),
            "smpl_model": os.path.abspath(smpl_model) if isinstance(smpl_model, (str, os.PathLike)) else None,
            "clothing_verts": clo_src}
    fingerprint = hashlib.sha256(json.dumps(args, sort_keys=True).encode() + _stat_digest(files + side).encode()).hexdigest()
    if reuse and not isinstance(faces, np.ndarray) and not isinstance(smpl_model, SmplModel):
        meta = _reusable(out, fingerprint)
        if meta is not None:
            if log:
                log(f"{out} is up to date")
            return meta
    stats_path, broken_path = os.path.join(data, STATS_FILE), os.path.join(data, BROKEN_FILE)
    stats = read_stats_txt(stats_path) if os.path.isfile(stats_path) else {}
    broken = _read_broken(broken_path) if os.path.isfile(broken_path) else {}
    loaded = {ph: _load_packed_phase(data, ph, pose_jump, check_rot, stats.get(ph)) for ph in PHASES}
    Vs = {ph: loaded[ph][0].shape[1] for ph in PHASES}
    V = Vs["train"]
    if len(set(Vs.values())) != 1:
        raise _fail(f"{data}: vertex count mismatch: train_disp.npy has {Vs['train']} vertices, test_disp.npy {Vs['test']}")
    model = _model(smpl_model)
    if model.n_vertices != V:
        raise _fail(f"{model.path}: vertex count mismatch: the SMPL model has {model.n_vertices} vertices, train_disp.npy {V}")
    verts, tmpl_faces, body_desc = _template_vertices("smpl" if template is None else template, model, None)
    F, faces_desc = _resolve_faces(faces, tmpl_faces, model, V, data)
    body = build_body(verts, F, model, "body")
    clothing = load_clothing_vertices(clo_src, V) if clo_src else None
    phases, notes, seq_how, folders = {}, {}, {}, {}
    for ph in PHASES:
        disp, pose, clo, ids, how, note, paths, names = loaded[ph]
        seq_how[ph] = how
        folders[ph] = os.path.relpath(os.path.dirname(paths["disp"]), data)
        if broken.get(ph):
            note = dict(note, broken_frames_when_packed=broken[ph])
        if note:
            notes[ph] = note
        lab = np.argmax(clo, 1)
        cut = np.flatnonzero((ids[1:] != ids[:-1]) | (lab[1:] != lab[:-1])) + 1
        bounds = [0] + cut.tolist() + [len(pose)]
        srcs, seen = [], {}
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a == b:
                continue
            base = names[int(ids[a])] if names else f"{ph}/{'seq' if how == 'sidecar' else 'pseudo'}{int(ids[a]):04d}"
            seen[base] = seen.get(base, 0) + 1
            name = base if seen[base] == 1 else f"{base}#{seen[base]}"
            srcs.append(_packed_source(name, disp, pose, a, b, int(lab[a]), {"rows": [a, b], "ids": how, "outfit": OUTFITS[int(lab[a])]},
                                       paths["disp"]))
        phases[ph] = srcs
    if log:
        log(f"packed files in {', '.join(sorted(set(folders.values())))}; sequence ids: "
            + ", ".join(f"{ph} {seq_how[ph]}" for ph in PHASES))
    meta = _base_meta(V, F, fps, "packed", body_desc, faces_desc, model)
    meta.update({"subjects": None, "sequences": [s.name for ph in PHASES for s in phases[ph]],
                 "split": {"method": "packed files"}, "sequence_ids": seq_how, "phase_folders": folders,
                 "pose_jump": float(pose_jump), "notes": notes,
                 "clothing_vertices": None if clothing is None else
                 {"file": CLOTHING_FILE, "count": int(len(clothing)), "source": clo_src},
                 "conversion": {"fingerprint": fingerprint, "data": os.path.abspath(data)}})
    tmp = _prepare_out(data, out)
    try:
        body.save(os.path.join(tmp, BODY_FILE))
        if clothing is not None:
            np.save(os.path.join(tmp, CLOTHING_FILE), clothing)
        meta = write_dataset(tmp, phases, meta, V, log)
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def detect_layout(data: str) -> str:
    """``"raw"`` (has ``sequences/``), ``"packed"`` (has ``train_disp.npy``, directly or in
    ``train/`` as the official packing writes it), else an error."""
    data = os.fspath(data)
    if not os.path.isdir(data):
        raise _fail(f"{data}: no such folder")
    if os.path.isdir(os.path.join(data, "sequences")):
        return "raw"
    if os.path.isfile(os.path.join(_phase_dir(data, "train"), "train_disp.npy")):
        return "packed"
    raise _fail(f"{data}: no CAPE data: expected the raw release (sequences/, minimal_body_shape/) or packed "
                f"training files (train/train_disp.npy, ... as the official lib/prep_data.py writes them, or train_disp.npy, ...)")


def convert(data: str, out: str, *, layout: str = "auto", faces=None, smpl_model=None, subjects=None, gender=None,
            split=None, test_sequences=None, test_subjects=None, test_fraction: float = 0.1, seed: int = 0,
            outfit_map=None, fps: float = DEFAULT_FPS, template=None, drop: int = DROP_FRAMES,
            max_bad_frames=MAX_BAD_FRAMES, clothing_verts=None, pose_jump: float = 0.5, check_rot: bool = True,
            reuse: bool = True, log: Callable[[str], None] | None = None) -> dict:
    """Convert a CAPE dataset folder (raw release or packed files; ``layout="auto"`` detects it)
    into the project's packed layout in ``out`` with ``body.npz``; the trainer's entry point.

    Args:
        data: the user's CAPE folder.
        out: output folder (created; files are replaced only once the conversion succeeded).
        faces: path (.obj/.ply/.npy/.npz) or (F, 3) array; default the template file's, the
            release's ``misc/smpl_tris.npy``, or the model's ``f``.
        smpl_model: path to the user's SMPL model (.npz/.pkl) or a :class:`SmplModel` (required).
        subjects, gender, split, test_sequences, test_subjects, test_fraction, seed, outfit_map,
            drop, max_bad_frames: raw only, see :func:`plan_raw` and :func:`convert_raw`.
        fps: frame rate recorded in meta (CAPE's capture and the official packing: 60).
        template: ``"mean-minimal"`` (raw default), ``"smpl"`` (packed default) or a mesh/array path.
        clothing_verts: the official code's clothing-vertex index file (``clothing_verts_idx.npy``,
            default ``<data>/misc/clothing_verts_idx.npy`` when there), recorded as the dataset's
            clothing vertices (see :func:`capenet.data.layout.recorded_clothing`).
        pose_jump, check_rot: packed only, see :func:`pseudo_sequence_ids` and the module doc.
        reuse: return the existing ``out/meta.json`` when inputs and options are unchanged.
        log: called with progress lines.
    Returns:
        the meta written to ``out/meta.json`` (see :mod:`capenet.data.layout`).
    """
    kind = detect_layout(data) if layout == "auto" else layout
    if kind == "raw":
        return convert_raw(data, out, faces=faces, smpl_model=smpl_model, subjects=subjects, gender=gender, split=split,
                           test_sequences=test_sequences, test_subjects=test_subjects, test_fraction=test_fraction,
                           seed=seed, outfit_map=outfit_map, fps=fps, template=template, drop=drop,
                           max_bad_frames=max_bad_frames, clothing_verts=clothing_verts, reuse=reuse, log=log)
    if kind == "packed":
        given = [n for n, v in (("subjects", subjects), ("gender", gender), ("split", split),
                                ("test sequences", test_sequences), ("test subjects", test_subjects),
                                ("outfit map", outfit_map)) if v]
        if given:
            raise _fail(f"{', '.join(given)}: only for the raw release; packed data keeps its train/test files")
        return convert_packed(data, out, faces=faces, smpl_model=smpl_model, template=template, fps=fps,
                              pose_jump=pose_jump, check_rot=check_rot, clothing_verts=clothing_verts, reuse=reuse, log=log)
    raise _fail(f"unknown layout {layout!r} (auto, raw or packed)")


# ======================================================================== CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m capenet.data.cape_reader",
        description="Convert the public CAPE dataset (your licensed copy) into this project's packed training layout "
                    "with a body asset (body.npz) of the dataset's topology. Nothing is downloaded; the output is "
                    "licensed material (non-commercial, not redistributable): keep it out of the repository.")
    ap.add_argument("--data", required=True, help="the CAPE folder: raw release (sequences/, minimal_body_shape/, misc/) "
                    "or packed files (<phase>/<phase>_disp.npy ... as the official lib/prep_data.py writes them, or flat)")
    ap.add_argument("--out", required=True, help="output dataset folder (e.g. data/cape/male, git-ignored)")
    ap.add_argument("--smpl-model", help="your SMPL model (.npz, or .pkl: only your own trusted file) "
                    "with J_regressor, weights, kintree_table, v_template, f")
    ap.add_argument("--faces", help="triangle list: .obj/.ply/.npy/.npz mesh in the dataset's vertex order "
                    "(default: the release's misc/smpl_tris.npy, else the model's f)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--packed", dest="layout", action="store_const", const="packed", help="--data holds the packed training files")
    g.add_argument("--raw", dest="layout", action="store_const", const="raw", help="--data is the raw release")
    ap.set_defaults(layout="auto")
    ap.add_argument("--split", choices=["official", "random"], help="raw: official (default): the official code's "
                    "train/test motions, trial rules and excluded motions; random: a seeded split by sequence "
                    "(--test-fraction, --seed). --test-sequences/--test-subjects give the test set instead")
    ap.add_argument("--gender", choices=["male", "female", "all"], help="raw: the subjects of one gender (from "
                    "misc/subj_genders.pkl); default male with the official split (as the official packing), all otherwise")
    ap.add_argument("--subjects", nargs="+", help="raw: subjects to convert (commas work too)")
    ap.add_argument("--test-sequences", nargs="+", help="raw: test sequences: ids <subject>/<outfit>_<seq>, folder or motion "
                    "names, or globs")
    ap.add_argument("--test-subjects", nargs="+", help="raw: subjects whose sequences are all test")
    ap.add_argument("--test-fraction", type=float, default=0.1, help="raw, --split random: fraction of sequences for test (0.1)")
    ap.add_argument("--seed", type=int, default=0, help="raw, --split random: seed of the split (0)")
    ap.add_argument("--outfit-map", nargs="+", help="raw: NAME=OUTFIT for other folder prefixes (OUTFIT one of "
                    f"{', '.join(OUTFITS)}, or skip), e.g. blazerlong=longlong; unmapped ones are left out")
    ap.add_argument("--max-bad-frames", default=str(MAX_BAD_FRAMES), help="raw: unreadable or corrupt frames are "
                    f"skipped up to this fraction of the frames (e.g. 0.01 or 1%%; default {MAX_BAD_FRAMES:g}); more fails")
    ap.add_argument("--clothing-verts", help="the official code's clothing-vertex index file (qianlim/CAPE "
                    "data/clothing_verts_idx.npy in your copy; default <data>/misc/clothing_verts_idx.npy when there): "
                    "recorded as the dataset's clothing vertices")
    ap.add_argument("--template", help="rest mesh of body.npz: mean-minimal (raw default), smpl (packed default), or a mesh/.npy path")
    ap.add_argument("--fps", type=float, default=DEFAULT_FPS, help=f"frame rate recorded in meta.json ({DEFAULT_FPS:g}: "
                    "CAPE's capture, every frame kept as in the official packing)")
    ap.add_argument("--drop-frames", type=int, default=DROP_FRAMES, help="raw: frames dropped at each end of a sequence (2)")
    ap.add_argument("--pose-jump", type=float, default=0.5, help="packed without sequence ids (no stats.txt or "
                    "<phase>_seq.npy): radians of a joint's rotation between frames that starts a pseudo-sequence (0.5)")
    ap.add_argument("--no-rot-check", action="store_true", help="packed: do not require rot to match rodrigues(pose)")
    ap.add_argument("--force", action="store_true", help="convert even when the output is up to date")
    ap.add_argument("--dry-run", action="store_true", help="raw: list sequences and the split, write nothing")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    log = None if args.quiet else (lambda m: print(f"cape_reader: {m}", file=sys.stderr, flush=True))
    try:
        if args.dry_run:
            if (args.layout if args.layout != "auto" else detect_layout(args.data)) != "raw":
                raise _fail("--dry-run lists raw releases only")
            plan = plan_raw(args.data, subjects=args.subjects, gender=args.gender, split=args.split,
                            test_sequences=args.test_sequences, test_subjects=args.test_subjects,
                            test_fraction=args.test_fraction, seed=args.seed, outfit_map=args.outfit_map,
                            drop=args.drop_frames)
            print(f"split: {plan.split['method']}, gender {plan.gender} (genders from {plan.genders_source})")
            for ph, seqs in (("train", plan.train), ("test", plan.test)):
                print(f"{ph}: {len(seqs)} sequences, {sum(s.n_frames for s in seqs)} frames")
                for s in seqs:
                    print(f"  {s.name} {s.n_frames}")
            if plan.outfits_skipped:
                print(_outfit_summary(plan.outfits_skipped))
            for s in plan.skipped:
                if not s.get("outfit"):
                    print(f"skipped: {s['sequence']}: {s['reason']}")
            return 0
        meta = convert(args.data, args.out, layout=args.layout, faces=args.faces, smpl_model=args.smpl_model,
                       subjects=args.subjects, gender=args.gender, split=args.split, test_sequences=args.test_sequences,
                       test_subjects=args.test_subjects, test_fraction=args.test_fraction, seed=args.seed,
                       outfit_map=args.outfit_map, fps=args.fps, template=args.template, drop=args.drop_frames,
                       max_bad_frames=args.max_bad_frames, clothing_verts=args.clothing_verts, pose_jump=args.pose_jump,
                       check_rot=not args.no_rot_check, reuse=not args.force, log=log)
    except (CapeDataError, OSError) as exc:
        print(f"cape_reader: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    ph = meta["phases"]
    print(f"{args.out}: {ph['train']['frames']} train frames in {len(ph['train']['sequences'])} sequences, "
          f"{ph['test']['frames']} test frames in {len(ph['test']['sequences'])} sequences, "
          f"{meta['vertex_count']} vertices, {meta['topology_hash']}")
    if meta.get("skipped_outfits"):
        print(_outfit_summary(meta["skipped_outfits"]))
    if meta.get("bad_frames", {}).get("count"):
        b = meta["bad_frames"]
        print(f"skipped {b['count']} unreadable or corrupt frames of {b['of_frames']} (meta.json 'bad_frames')")
    return 0


if __name__ == "__main__":
    sys.exit(main())
