"""Converting a CAPE dataset folder (the raw release, :mod:`capenet.data.cape.release`, or the packed
training files, :mod:`capenet.data.cape.packed`) into the project's packed layout
(:mod:`capenet.data.layout`) with ``body.npz``.

Raw: displacements are ``v_cano − minimal`` of the frame's subject, in metres, in the SMPL frame (Y
up, facing +Z), which is the body frame here (``smpl_to_body`` = identity), so the stored rotations
are ``rodrigues(pose)`` (24 matrices, row-major). Every other frame is kept (the official
``sample_rate`` 1), so the data is at CAPE's capture rate, 60 fps (``meta.json["fps"]``). Corrupt
frames are skipped and counted (:mod:`capenet.data.cape.badframes`). The sequences of each phase come
from :func:`capenet.data.cape.split.plan_raw`.

Memory: frames are streamed into the output ``.npy`` memmap one sequence chunk at a time
(:class:`capenet.data.layout.SequenceSource` into :func:`capenet.data.layout.write_dataset`),
without holding all sequences in memory. The output is staged and a conversion of unchanged inputs
is skipped (:mod:`capenet.data.cape.output`).
"""
from __future__ import annotations

import os
from typing import Callable

import numpy as np

from cape_addon.core.npzio import save_npz

from ..layout import SequenceSource, write_dataset
from .assets import BodyAsset, body_asset, body_inputs, clothing_source
from .badframes import MAX_BAD_FRAMES, bad_record, check_bad, drop_bad, fraction, probe_all, reason
from .common import PHASES, CapeDataError, fail
from .output import MINIMAL_FILE, check_out, staging, up_to_date
from .packed import BROKEN_FILE, PACKED_ARRAYS, STATS_FILE, PackedPhase, load_packed_phase, packed_sources, \
    phase_dir, read_broken, read_stats_txt
from .release import DROP_FRAMES, MISC_FACES, MISC_GENDERS, RawSequence, load_minimal_bodies, parse_outfit_map, \
    read_frame, rodrigues_flat
from .split import RawPlan, plan_raw

__all__ = ["DEFAULT_FPS", "convert", "convert_raw", "convert_packed", "detect_layout"]

#: CAPE's capture rate. The official packing (qianlim/CAPE lib/prep_data.py) says "CAPE data are
#: captured at 60FPS" and its dataset configs pack with sample_rate 1, so the packed files are at
#: 60 fps as well.
DEFAULT_FPS = 60.0
_CHUNK = 256

Log = Callable[[str], None]


def _conversion(fp: str, data: str) -> dict:
    return {"conversion": {"fingerprint": fp, "data": os.path.abspath(data)}}


# ======================================================================== raw conversion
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
                    late[f] = reason(f, exc)
                    continue
                pose[i] = p
                disp[i] = v - minimal
            yield pose, rodrigues_flat(pose), disp
    return SequenceSource(seq.name, seq.n_frames, seq.outfit, chunks, seq.info)


def _raw_meta(asset: BodyAsset, plan: RawPlan, *, fps: float, drop: int, outfit_map, fp: str, data: str) -> dict:
    """meta.json of a raw conversion but its sequences, its skipped folders and bad frames."""
    subj = plan.subjects
    return dict(asset.meta("raw", fps), subjects=subj, gender=plan.gender,
                genders={s: plan.genders.get(s) for s in subj}, genders_source=plan.genders_source,
                sequences=None, split=plan.split, dropped_frames=int(drop), skipped=None,
                skipped_outfits=plan.outfits_skipped, outfit_map=parse_outfit_map(outfit_map),
                minimal_bodies=MINIMAL_FILE, bad_frames=None, **_conversion(fp, data))


def _write_raw(tmp: str, plan: RawPlan, minimal: dict[str, np.ndarray], bad: dict[str, str], max_bad: float,
               meta: dict, data: str, log: Log | None) -> dict:
    """Write the phases of a raw conversion into ``tmp`` without the ``bad`` frames; frames found
    corrupt only while writing are added to ``bad`` and the phases written once more without them."""
    V = int(meta["vertex_count"])
    total = sum(s.n_frames for s in plan.train + plan.test)
    for attempt in range(2):
        train, gone_tr = drop_bad(plan.train, bad)
        test, gone_te = drop_bad(plan.test, bad)
        if not train:
            raise fail(f"{data}: no training frame is readable")
        if bad and log:
            log(f"skipping {len(bad)} unreadable or corrupt frames of {total} (meta.json 'bad_frames')")
        meta = dict(meta, sequences=[s.name for s in train + test], skipped=plan.skipped + gone_tr + gone_te,
                    bad_frames=bad_record(bad, total, max_bad, data))
        late: dict[str, str] = {}
        phases = {"train": [_raw_source(s, minimal[s.subject], late) for s in train],
                  "test": [_raw_source(s, minimal[s.subject], late) for s in test]}
        meta = write_dataset(tmp, phases, meta, V, log)
        if not late:
            return meta
        if attempt:
            f, why = next(iter(late.items()))
            raise fail(f"{f}: {why} (found while writing the dataset again; was the release changing?)")
        bad.update(late)
        check_bad(bad, total, max_bad)
        if log:
            log(f"{len(late)} frames turned out corrupt while converting; writing the dataset again without them")
    raise AssertionError("unreachable")


def convert_raw(data: str, out: str, *, faces=None, smpl_model=None, subjects=None, gender=None, split=None,
                test_sequences=None, test_subjects=None, test_fraction: float = 0.1, seed: int = 0, outfit_map=None,
                fps: float = DEFAULT_FPS, template=None, drop: int = DROP_FRAMES, max_bad_frames=MAX_BAD_FRAMES,
                clothing_verts=None, reuse: bool = True, log: Log | None = None) -> dict:
    """Convert a raw CAPE release (see the module doc) into the packed layout in ``out``.

    The sequences come from :func:`plan_raw`. Every frame is checked (:func:`probe_frame`) before
    anything is written; unreadable or corrupt frames are skipped and counted (``meta.json``
    ``"bad_frames"``), and the conversion fails only when they are more than ``max_bad_frames``
    (a fraction, default 1 %) of the frames to convert. A frame found corrupt only while its
    vertices are read is skipped as well (the phases are written once more without it).

    Returns the meta written to ``out/meta.json``. Raises :class:`CapeDataError`.
    """
    data = os.fspath(data)
    check_out(data, out)
    max_bad = fraction(max_bad_frames)
    plan = plan_raw(data, subjects=subjects, gender=gender, split=split, test_sequences=test_sequences,
                    test_subjects=test_subjects, test_fraction=test_fraction, seed=seed, outfit_map=outfit_map,
                    drop=drop, log=log)
    subj, seqs = plan.subjects, plan.train + plan.test
    clo_src = clothing_source(clothing_verts, data)
    body_opts, body_files, can_reuse = body_inputs(faces, smpl_model, template, clo_src)
    options = dict(body_opts, layout="raw", data=os.path.abspath(data), subjects=subj, gender=plan.gender,
                   split=plan.split, outfit_map=parse_outfit_map(outfit_map), fps=float(fps), drop=int(drop),
                   max_bad_frames=max_bad, train=[s.name for s in plan.train], test=[s.name for s in plan.test])
    files = [f for s in seqs for f in s.files]
    files += [os.path.join(data, "minimal_body_shape", s, f"{s}_minimal.npy") for s in subj] + body_files
    files += [os.path.join(data, m) for m in (MISC_FACES, MISC_GENDERS) if os.path.isfile(os.path.join(data, m))]
    fp, meta = up_to_date(out, options, files, reuse=reuse and can_reuse, log=log)
    if meta is not None:
        return meta
    minimal = load_minimal_bodies(data, subj)
    V = next(iter(minimal.values())).shape[0]
    asset = body_asset(smpl_model, V, "the minimal bodies", template=template, faces=faces, data=data,
                       clothing_src=clo_src, minimal=minimal)
    # every frame checked before anything is written (the official packing skips and lists
    # frames np.load cannot read, lib/prep_data.py; here any defect of a frame counts)
    bad = probe_all(seqs, V, log)
    check_bad(bad, sum(s.n_frames for s in seqs), max_bad)
    meta = _raw_meta(asset, plan, fps=fps, drop=drop, outfit_map=outfit_map, fp=fp, data=data)
    with staging(data, out) as tmp:
        asset.save(tmp)
        save_npz(os.path.join(tmp, MINIMAL_FILE), {s: v.astype(np.float32) for s, v in minimal.items()})
        meta = _write_raw(tmp, plan, minimal, bad, max_bad, meta, data, log)
    return meta


# ======================================================================== packed conversion
def _load_packed(data: str, pose_jump: float, check_rot: bool) -> tuple[dict[str, PackedPhase], dict[str, list[str]]]:
    """``({phase: PackedPhase}, {phase: broken frames listed when packed})``; one vertex count for both phases."""
    stats_path, broken_path = os.path.join(data, STATS_FILE), os.path.join(data, BROKEN_FILE)
    stats = read_stats_txt(stats_path) if os.path.isfile(stats_path) else {}
    broken = read_broken(broken_path) if os.path.isfile(broken_path) else {}
    loaded = {ph: load_packed_phase(data, ph, pose_jump, check_rot, stats.get(ph)) for ph in PHASES}
    Vs = {ph: loaded[ph].n_vertices for ph in PHASES}
    if len(set(Vs.values())) != 1:
        raise fail(f"{data}: vertex count mismatch: train_disp.npy has {Vs['train']} vertices, test_disp.npy {Vs['test']}")
    return loaded, broken


def _packed_meta(asset: BodyAsset, loaded: dict[str, PackedPhase], broken: dict[str, list[str]], phases: dict,
                 data: str, *, fps: float, pose_jump: float, fp: str) -> dict:
    notes = {}
    for ph in PHASES:
        note = dict(loaded[ph].notes, **({"broken_frames_when_packed": broken[ph]} if broken.get(ph) else {}))
        if note:
            notes[ph] = note
    return dict(asset.meta("packed", fps), subjects=None, sequences=[s.name for ph in PHASES for s in phases[ph]],
                split={"method": "packed files"}, sequence_ids={ph: loaded[ph].how for ph in PHASES},
                phase_folders=_phase_folders(loaded, data), pose_jump=float(pose_jump), notes=notes, **_conversion(fp, data))


def _phase_folders(loaded: dict[str, PackedPhase], data: str) -> dict[str, str]:
    return {ph: os.path.relpath(os.path.dirname(loaded[ph].paths["disp"]), data) for ph in PHASES}


def convert_packed(data: str, out: str, *, faces=None, smpl_model=None, template="smpl", fps: float = DEFAULT_FPS,
                   pose_jump: float = 0.5, check_rot: bool = True, clothing_verts=None, reuse: bool = True,
                   log: Log | None = None) -> dict:
    """Convert CAPE's packed training files (see :mod:`capenet.data.cape.packed`) into the packed
    layout in ``out``, keeping their train/test split. Returns the meta written. Raises :class:`CapeDataError`."""
    data = os.fspath(data)
    if not os.path.isdir(data):
        raise fail(f"{data}: no such folder")
    check_out(data, out)
    clo_src = clothing_source(clothing_verts, data)
    body_opts, body_files, can_reuse = body_inputs(faces, smpl_model, template, clo_src)
    options = dict(body_opts, layout="packed", data=os.path.abspath(data), fps=float(fps), pose_jump=float(pose_jump),
                   check_rot=bool(check_rot))
    files = [os.path.join(d, f"{ph}_{k}.npy") for ph in PHASES for d in (data, os.path.join(data, ph))
             for k in PACKED_ARRAYS + ("rot", "seq")]
    files += [os.path.join(data, n) for n in (STATS_FILE, BROKEN_FILE, MISC_FACES)] + body_files
    fp, meta = up_to_date(out, options, files, reuse=reuse and can_reuse, log=log)
    if meta is not None:
        return meta
    loaded, broken = _load_packed(data, pose_jump, check_rot)
    V = loaded["train"].n_vertices
    asset = body_asset(smpl_model, V, "train_disp.npy", template="smpl" if template is None else template, faces=faces,
                       data=data, clothing_src=clo_src)
    phases = {ph: packed_sources(ph, loaded[ph]) for ph in PHASES}
    if log:
        log(f"packed files in {', '.join(sorted(set(_phase_folders(loaded, data).values())))}; sequence ids: "
            + ", ".join(f"{ph} {loaded[ph].how}" for ph in PHASES))
    meta = _packed_meta(asset, loaded, broken, phases, data, fps=fps, pose_jump=pose_jump, fp=fp)
    with staging(data, out) as tmp:
        asset.save(tmp)
        meta = write_dataset(tmp, phases, meta, V, log)
    return meta


# ======================================================================== either
def detect_layout(data: str) -> str:
    """``"raw"`` (has ``sequences/``), ``"packed"`` (has ``train_disp.npy``, directly or in
    ``train/`` as the official packing writes it), else an error."""
    data = os.fspath(data)
    if not os.path.isdir(data):
        raise fail(f"{data}: no such folder")
    if os.path.isdir(os.path.join(data, "sequences")):
        return "raw"
    if os.path.isfile(os.path.join(phase_dir(data, "train"), "train_disp.npy")):
        return "packed"
    raise fail(f"{data}: no CAPE data: expected the raw release (sequences/, minimal_body_shape/) or packed "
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
            raise fail(f"{', '.join(given)}: only for the raw release; packed data keeps its train/test files")
        return convert_packed(data, out, faces=faces, smpl_model=smpl_model, template=template, fps=fps,
                              pose_jump=pose_jump, check_rot=check_rot, clothing_verts=clothing_verts, reuse=reuse, log=log)
    raise fail(f"unknown layout {layout!r} (auto, raw or packed)")



