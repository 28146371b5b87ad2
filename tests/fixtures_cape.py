"""Synthetic data in the public CAPE dataset's layouts, for the reader's tests.

Nothing here comes from CAPE or SMPL (neither may be redistributed): the "body" is a
procedurally generated capsule of a few hundred vertices, poses and displacements are random,
and the "SMPL model" is a made-up rig for that capsule with SMPL's keys and 24-joint tree.
"""
from __future__ import annotations

import os
import struct

import numpy as np

from cape_addon.core.body import SMPL_PARENTS
from cape_addon.core.rotations import axis_angle_to_matrix

OUTFITS = ("shortlong", "shortshort", "longshort", "longlong")



def _minimal_body(root, subject, base, rng, truth):
    """A subject's minimal body (a scaled, jittered ``base``), written where the release keeps it
    (``minimal_body_shape/<subject>/<subject>_minimal.npy``) and kept in ``truth``."""
    minimal = base * rng.uniform(0.9, 1.1, 3) + rng.normal(scale=1e-3, size=base.shape)
    mdir = os.path.join(root, "minimal_body_shape", subject)
    os.makedirs(mdir, exist_ok=True)
    np.save(os.path.join(mdir, f"{subject}_minimal.npy"), minimal)
    truth["minimal"][subject] = minimal
    return minimal

def capsule(n_rings: int = 14, n_seg: int = 18, height: float = 1.7, radius: float = 0.18):
    """A closed UV capsule standing on y = 0 (Y up): (V (2 + (n_rings-1)·n_seg, 3), F (F, 3))."""
    verts = [(0.0, 0.0, 0.0)]
    for r in range(1, n_rings):
        t = r / n_rings
        y = height * t
        rad = radius * np.sin(np.pi * t) ** 0.5
        for s in range(n_seg):
            a = 2 * np.pi * s / n_seg
            verts.append((rad * np.cos(a), y, rad * np.sin(a)))
    verts.append((0.0, height, 0.0))
    V = np.array(verts)
    top = len(V) - 1
    ring = lambda r, s: 1 + (r - 1) * n_seg + s % n_seg  # noqa: E731
    F = []
    for s in range(n_seg):
        F.append((0, ring(1, s + 1), ring(1, s)))
        F.append((top, ring(n_rings - 1, s), ring(n_rings - 1, s + 1)))
    for r in range(1, n_rings - 1):
        for s in range(n_seg):
            a, b, c, d = ring(r, s), ring(r, s + 1), ring(r + 1, s), ring(r + 1, s + 1)
            F.append((a, b, d))
            F.append((a, d, c))
    return V, np.array(F, dtype=np.int64)


def fake_smpl_model(verts: np.ndarray, faces: np.ndarray, seed: int = 0) -> dict:
    """A made-up rig with SMPL's keys: J_regressor (24, V), weights (V, 24), kintree_table (2, 24)
    (root parent 4294967295 as in SMPL's files), v_template, f (uint32)."""
    rng = np.random.default_rng(seed)
    lo, hi = verts.min(0), verts.max(0)
    joints = lo + (hi - lo) * rng.uniform(0.2, 0.8, (24, 3))
    d2 = ((verts[:, None, :] - joints[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 0.02)
    w /= w.sum(1, keepdims=True)
    Jr = np.zeros((24, len(verts)))
    for j in range(24):
        near = np.argsort(d2[:, j])[:4]
        Jr[j, near] = 0.25
    kt = np.array([[4294967295] + list(SMPL_PARENTS[1:]), list(range(24))], dtype=np.int64)
    return {"J_regressor": Jr, "weights": w, "kintree_table": kt, "v_template": verts.astype(np.float64),
            "f": faces.astype(np.uint32)}


def write_obj(path: str, verts: np.ndarray, faces: np.ndarray, quads: bool = False) -> None:
    """OBJ with ``v``, ``vt``, ``vn`` lines and ``f a/t/n`` faces; ``quads`` merges triangle
    pairs (a, b, d), (a, d, c) back into quads to exercise triangulation."""
    with open(path, "w") as fh:
        fh.write("# synthetic test mesh\n")
        for v in verts:
            fh.write(f"v {v[0]:.9g} {v[1]:.9g} {v[2]:.9g}\n")
        fh.write("vt 0 0\nvn 0 1 0\n")
        k = 0
        while k < len(faces):
            f = faces[k]
            if quads and k + 1 < len(faces) and faces[k + 1][0] == f[0] and faces[k + 1][1] == f[2]:
                g = faces[k + 1]
                fh.write("f " + " ".join(f"{i + 1}/1/1" for i in (f[0], f[1], f[2], g[2])) + "\n")
                k += 2
            else:
                fh.write("f " + " ".join(f"{i + 1}//1" for i in f) + "\n")
                k += 1


def write_ply(path: str, verts: np.ndarray, faces: np.ndarray, binary: bool = True) -> None:
    """PLY (binary little-endian or ascii) with an extra vertex property and uchar/int face lists."""
    head = ["ply", "format " + ("binary_little_endian 1.0" if binary else "ascii 1.0"), "comment synthetic",
            f"element vertex {len(verts)}", "property float x", "property float y", "property float z",
            "property uchar red", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        if binary:
            for v in verts:
                fh.write(struct.pack("<fffB", *v, 200))
            for f in faces:
                fh.write(struct.pack("<Biii", 3, *f))
        else:
            for v in verts:
                fh.write(f"{v[0]:.9g} {v[1]:.9g} {v[2]:.9g} 200\n".encode())
            for f in faces:
                fh.write(f"3 {f[0]} {f[1]} {f[2]}\n".encode())


def smooth_disp(verts: np.ndarray, rng, t: float) -> np.ndarray:
    """A smooth displacement field (metres, a few cm) that drifts with time ``t``."""
    k = rng.normal(size=(3, 3)) * 3
    ph = rng.uniform(0, 2 * np.pi, 3)
    return 0.02 * np.sin(verts @ k + ph + t)


RAW_SEQUENCES = {
    "00032": ["longlong_ATUsquat", "shortshort_hips", "shortlong_tilt_twist_left"],
    "00096": ["longshort_ballerina_spin", "longlong_hips"],
}


def write_raw_release(root: str, sequences: dict[str, list[str]] | None = None, n_frames: int = 10, seed: int = 0):
    """A raw release in CAPE's layout under ``root``; returns the truth for the tests:
    ``{"verts", "faces", "minimal": {subject: (V, 3)}, "seqs": {"<subject>/<folder>": {"pose" (T, 72),
    "v_cano" (T, V, 3), "frames" [int], "files" [path]}}}``.

    Frame files are ``<folder>.<frame:06d>.npz`` for the first subject and
    ``<motion>.<frame:06d>.npz`` for the others (both namings are read); frames start at 1."""
    sequences = sequences or RAW_SEQUENCES
    rng = np.random.default_rng(seed)
    base, faces = capsule()
    truth = {"verts": base, "faces": faces, "minimal": {}, "seqs": {}}
    for si, (subject, folders) in enumerate(sequences.items()):
        minimal = _minimal_body(root, subject, base, rng, truth)
        for folder in folders:
            fdir = os.path.join(root, "sequences", subject, folder)
            os.makedirs(fdir, exist_ok=True)
            stem = folder if si == 0 else folder.partition("_")[2]
            poses = rng.normal(scale=0.3, size=(n_frames, 72))
            frng = np.random.default_rng(rng.integers(1 << 30))
            v_cano = np.stack([minimal + smooth_disp(minimal, np.random.default_rng(frng.integers(1 << 30)), 0.1 * t)
                               for t in range(n_frames)])
            files, frames = [], []
            for t in range(n_frames):
                fn = os.path.join(fdir, f"{stem}.{t + 1:06d}.npz")
                transl = rng.normal(size=3)
                np.savez(fn, pose=poses[t], v_cano=v_cano[t], v_posed=v_cano[t] + transl, transl=transl)
                files.append(fn)
                frames.append(t + 1)
            truth["seqs"][f"{subject}/{folder}"] = {"pose": poses, "v_cano": v_cano, "frames": frames, "files": files,
                                                    "subject": subject, "outfit": OUTFITS.index(folder.split("_")[0])}
    return truth


def rodrigues_flat(pose: np.ndarray) -> np.ndarray:
    p = np.asarray(pose).reshape(-1, 24, 3)
    return axis_angle_to_matrix(p).reshape(len(p), 216)


def write_packed(root: str, V: int, seq_lengths: dict[str, list[int]] | None = None, seed: int = 1, sidecar: bool = False):
    """CAPE's packed training files under ``root``: per phase, concatenated sequences whose poses
    move smoothly within a sequence and jump between sequences; one outfit per sequence.
    Returns ``{phase: {"disp", "pose", "rot", "clo_label", "bounds" [(a, b)], "outfits" [int]}}``."""
    seq_lengths = seq_lengths or {"train": [12, 9, 15], "test": [8, 11]}
    rng = np.random.default_rng(seed)
    os.makedirs(root, exist_ok=True)
    out = {}
    for phase, lengths in seq_lengths.items():
        poses, disps, labels, bounds, outfits, ids = [], [], [], [], [], []
        a = 0
        for k, T in enumerate(lengths):
            start = rng.uniform(-1.2, 1.2, 72)
            step = rng.normal(scale=0.01, size=72)
            poses.append(start + step * np.arange(T)[:, None])
            disps.append(rng.normal(scale=0.01, size=(T, V, 3)))
            o = int(rng.integers(4))
            lab = np.zeros((T, 4))
            lab[:, o] = 1
            labels.append(lab)
            bounds.append((a, a + T))
            outfits.append(o)
            ids.append(np.full(T, 100 + k))
            a += T
        d = {"pose": np.concatenate(poses).astype(np.float32), "disp": np.concatenate(disps).astype(np.float32),
             "clo_label": np.concatenate(labels).astype(np.float32)}
        d["rot"] = rodrigues_flat(d["pose"].astype(np.float64)).astype(np.float32)
        for name, arr in d.items():
            np.save(os.path.join(root, f"{phase}_{name}.npy"), arr)
        if sidecar:
            np.save(os.path.join(root, f"{phase}_seq.npy"), np.concatenate(ids).astype(np.int64))
        out[phase] = dict(d, bounds=bounds, outfits=outfits)
    return out


# ----------------------------------------------------------------------------- the official layouts
# Laid out as the official code reads and writes them (facts about qianlim/CAPE lib/prep_data.py,
# data/dataset_configs.py and qianlim/cape_utils dataset_utils.py; none of their code or data):
# sequences/<subject>/<outfit>_<motion>/<outfit>_<motion>.<frame:06d>.npz with pose (72,),
# v_cano, v_posed (V, 3), transl (3,); minimal_body_shape/<subject>/<subject>_minimal.npy (V, 3);
# misc/smpl_tris.npy (F, 3); misc/subj_genders.pkl, a pickled dict subject -> "male"/"female"
# that may name subjects the release does not ship. The mesh is the capsule above, not SMPL's.

#: subjects of the official male (00032, 00122) and female (00159, 00134) protocols, one in
#: neither (00096); outfits beyond the four types; excluded motions; 00134's two-trial motions
OFFICIAL_RELEASE = {
    "00032": ["longlong_ATUsquat", "shortlong_ballerina_spin", "shortshort_jumping_jacks", "poloshort_basketball",
              "longshort_soccer"],
    "00122": ["shortlong_hips", "shirtshort_punching", "longlong_running_on_the_spot"],
    "00096": ["longlong_hips"],
    "00159": ["longshort_bend_twist", "shortshort_squats"],
    "00134": ["longlong_athletics_trial1", "longlong_athletics_trial2", "longlong_climb_trial1", "longlong_climb_trial2",
              "longlong_twist_trial1", "longlong_twist_trial2", "longlong_babysit_trial1", "blazerlong_soccer_trial2"],
}
#: the fake gender list: the release's subjects and two it does not ship (made-up ids)
OFFICIAL_GENDERS = {"00032": "male", "00122": "male", "00096": "male", "00159": "female", "00134": "female",
                    "09998": "male", "09999": "female"}
#: what the official protocol makes of OFFICIAL_RELEASE, per gender
OFFICIAL_SPLIT = {
    "male": {"train": {"00032/longlong_ATUsquat", "00122/shortlong_hips"},
             "test": {"00032/shortlong_ballerina_spin", "00032/longshort_soccer"}},
    "female": {"train": {"00159/shortshort_squats", "00134/longlong_athletics_trial1", "00134/longlong_climb_trial1"},
               "test": {"00159/longshort_bend_twist", "00134/longlong_climb_trial2", "00134/longlong_twist_trial2"}},
}


def write_official_release(root: str, sequences: dict[str, list[str]] | None = None, n_frames: int = 7, seed: int = 0,
                           genders: dict[str, str] | None = None):
    """A raw release as the official code reads it (see above); returns the truth like
    :func:`write_raw_release` plus ``"smpl_tris"`` (the misc triangle list: the capsule's
    triangles in another row order than :func:`capsule` gives, so it can be told apart)."""
    import pickle

    sequences = sequences or OFFICIAL_RELEASE
    rng = np.random.default_rng(seed)
    base, faces = capsule()
    tris = np.roll(faces, 7, axis=0).astype(np.int32)
    truth = {"verts": base, "faces": faces, "smpl_tris": tris, "minimal": {}, "seqs": {}}
    os.makedirs(os.path.join(root, "misc"), exist_ok=True)
    np.save(os.path.join(root, "misc", "smpl_tris.npy"), tris)
    with open(os.path.join(root, "misc", "subj_genders.pkl"), "wb") as fh:
        pickle.dump(dict(OFFICIAL_GENDERS if genders is None else genders), fh, protocol=2)
    for subject, folders in sequences.items():
        minimal = _minimal_body(root, subject, base, rng, truth)
        for folder in folders:
            fdir = os.path.join(root, "sequences", subject, folder)
            os.makedirs(fdir, exist_ok=True)
            poses = rng.normal(scale=0.3, size=(n_frames, 72))
            v_cano = np.stack([minimal + smooth_disp(minimal, np.random.default_rng(rng.integers(1 << 30)), 0.1 * t)
                               for t in range(n_frames)])
            files = []
            for t in range(n_frames):
                fn = os.path.join(fdir, f"{folder}.{t + 1:06d}.npz")
                transl = rng.normal(size=3)
                np.savez(fn, pose=poses[t], v_cano=v_cano[t], v_posed=v_cano[t] + transl, transl=transl)
                files.append(fn)
            prefix = folder.split("_")[0]
            truth["seqs"][f"{subject}/{folder}"] = {"pose": poses, "v_cano": v_cano, "frames": list(range(1, n_frames + 1)),
                                                    "files": files, "subject": subject,
                                                    "outfit": OUTFITS.index(prefix) if prefix in OUTFITS else None}
    return truth


#: the sequences of a fake official packing: (subject, motion, outfit, frames) per phase
OFFICIAL_PACKED = {
    "train": [("00032", "ATUsquat", "longlong", 12), ("00032", "hips", "shortlong", 9), ("00122", "hips", "longlong", 0),
              ("00122", "squats", "shortshort", 15)],
    "test": [("00032", "soccer", "longshort", 8), ("00122", "bend_twist", "shortlong", 11)],
}


def write_official_packed(root: str, V: int, sequences=None, flat: bool = False, seed: int = 2,
                          broken: dict[str, list[str]] | None = None):
    """Packed files as the official lib/prep_data.py writes them under its dataset folder
    ``root``: ``<phase>/<phase>_disp.npy`` (N, V, 3) float64, ``_pose`` (N, 72) float64, ``_rot``
    (N, 216) float64 (rodrigues per joint, row-major), ``_clo_label`` (N, 4) int64;
    ``stats.txt`` (per phase the lines ``<first> - <last>: <subject> <motion> <outfit>, <n>
    frames``, rows 1-based, then totals) and ``broken_frames.txt``. ``flat`` puts the arrays
    directly in ``root`` instead. A sequence of 0 frames (all broken) is listed, as the official
    code lists it. Returns ``{phase: {"disp", "pose", "rot", "clo_label", "bounds", "names"}}``."""
    sequences = sequences or OFFICIAL_PACKED
    rng = np.random.default_rng(seed)
    os.makedirs(root, exist_ok=True)
    out, stats = {}, []
    for phase, seqs in sequences.items():
        folder = root if flat else os.path.join(root, phase)
        os.makedirs(folder, exist_ok=True)
        poses, disps, labels, bounds, names, lines = [], [], [], [], [], []
        n = 0
        for subj, motion, outfit, T in seqs:
            start = rng.uniform(-1.2, 1.2, 72)
            poses.append(start + rng.normal(scale=0.01, size=72) * np.arange(T)[:, None])
            disps.append(rng.normal(scale=0.01, size=(T, V, 3)))
            labels.append(np.tile((np.array(OUTFITS) == outfit).astype(np.int64), (T, 1)))
            lines.append(f"{n + 1} - {n + T}: {subj} {motion} {outfit}, {T} frames\n")
            if T:
                bounds.append((n, n + T))
                names.append(f"{subj}/{outfit}_{motion}")
            n += T
        d = {"disp": np.concatenate(disps), "pose": np.concatenate(poses), "clo_label": np.concatenate(labels)}
        d["rot"] = rodrigues_flat(d["pose"])
        for name, arr in d.items():
            np.save(os.path.join(folder, f"{phase}_{name}.npy"), arr)
        counts = d["clo_label"].sum(0)
        stats.append(f"-----------{phase.upper()} SET-----------\n" + "".join(lines)
                     + "\nTotal sequences: {'shortlong': 0, 'shortshort': 0, 'longshort': 0, 'longlong': 0} \n"
                     + "Total: {} shortlong, {} shortshort, {} longshort, {} longlong\n".format(*counts)
                     + f"Total: {n} {phase} examples\n\n")
        out[phase] = dict(d, bounds=bounds, names=names)
    with open(os.path.join(root, "stats.txt"), "w") as fh:
        fh.write("".join(stats))
    with open(os.path.join(root, "broken_frames.txt"), "w") as fh:
        for phase in sequences:
            fh.write(f"-----------{phase.upper()} SET-----------\nBroken frames that are not packed:\n")
            for f in (broken or {}).get(phase, []):
                fh.write(f"{f}\n")
    return out
