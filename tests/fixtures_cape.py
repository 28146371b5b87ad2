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
        minimal = base * rng.uniform(0.9, 1.1, 3) + rng.normal(scale=1e-3, size=base.shape)
        mdir = os.path.join(root, "minimal_body_shape", subject)
        os.makedirs(mdir, exist_ok=True)
        np.save(os.path.join(mdir, f"{subject}_minimal.npy"), minimal)
        truth["minimal"][subject] = minimal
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
