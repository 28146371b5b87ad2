"""The pictures of ``make eval`` that show decoded meshes, rendered while measuring: they need
the bundle (its decoder) and the data's test split, which the page writer
(:mod:`capenet.evaluate_report`, from ``eval/report.json`` alone) has not. :func:`render_all`
renders them into ``docs/images/`` and returns what the report records of them (``pictures``:
each one's PNG and what it showed, for its caption).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import numpy as np

from cape_addon.core.bundle import load_bundle
from cape_addon.core.runtime import Decoder, encode, sample_z

from .data.layout import read_dataset
from .evaluate import _pose126, motion_inputs, repeat_rows
from .pictures import garment_colours, posed, render_coloured

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def render_all(bundle_dir: str, data_dir: str, images: str) -> dict:
    """Render the pictures of decoded meshes into the folder ``images`` (the dynamics picture
    only for a motion bundle). Returns the report's ``pictures``: {name: {"png": path relative
    to the repository, and what the picture showed}}."""
    out = {}
    for name, render in (("side_by_side", render_side_by_side), ("evaluation", render_pictures), ("samples", render_samples)):
        pic = os.path.join(images, f"{name}.png")
        render(bundle_dir, data_dir, pic)
        out[name] = {"png": os.path.relpath(os.path.abspath(pic), ROOT)}
    if load_bundle(bundle_dir).motion is not None:
        pic = os.path.join(images, "dynamics.png")
        shown = render_dynamics(bundle_dir, data_dir, pic)
        out["dynamics"] = {"png": os.path.relpath(os.path.abspath(pic), ROOT), **shown}
    return out


def render_pictures(bundle_dir: str, data_dir: str, out_png: str, frames=(0, 1, 2), n_samples: int = 2) -> None:
    """Ground truth vs reconstruction vs samples, clothed and posed, one row per test frame."""
    bundle = load_bundle(bundle_dir)
    test = read_dataset(data_dir, "test")
    body = bundle.body
    dec = Decoder(bundle)
    seqs = np.asarray(test.seq)[:repeat_rows(test)[1]]  # not the repeats (make eval's noise floor)
    starts = [int(np.flatnonzero(seqs == s)[len(np.flatnonzero(seqs == s)) // 2]) for s in np.unique(seqs)[: len(frames) * 3: 3]]
    meshes, labels, colors = [], [], []
    for k in starts[: len(frames)]:
        gt = np.asarray(test.disp[k:k + 1], np.float32)
        rot = np.asarray(test.rot[k], np.float64).reshape(1, 24, 3, 3)
        p126, oh = _pose126(test.rot[k:k + 1]), np.asarray(test.clo_label[k:k + 1], np.float32)
        mu, _ = encode(bundle, gt)
        rec = dec.decode(mu, p126, oh)
        smp = dec.decode(np.stack([sample_z(50 + j, bundle.latent_size) for j in range(n_samples)]),
                         np.repeat(p126, n_samples, 0), np.repeat(oh, n_samples, 0))
        from cape_addon.core.body import forward_kinematics, skin

        T = forward_kinematics(body.joints, body.parents, rot)
        outfit_name = bundle.outfits[int(oh.argmax())]
        for name, d, col in [("ground truth", gt[0], (0.75, 0.55, 0.45)), ("reconstruction", rec[0], (0.35, 0.5, 0.75))] + \
                [(f"sample z{j + 1}", smp[j], (0.4, 0.65, 0.45)) for j in range(n_samples)]:
            meshes.append(skin(body.vertices + d, body.weights, T)[0])
            labels.append(f"{name} · {outfit_name}")
            colors.append(col)
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "m.npz")
        np.savez(npz, faces=body.faces, vertices=np.stack(meshes), labels=np.array(labels), colors=np.array(colors))
        cols = 2 + n_samples
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "render_meshes.py"), npz, out_png,
                        "--rows", str(len(meshes) // cols), "--size", f"{cols * 450}x{(len(meshes) // cols) * 700}"],
                       check=True, capture_output=True)


def render_side_by_side(bundle_dir: str, data_dir: str, out_png: str, n_sequences: int = 2, n_frames: int = 4) -> None:
    """Simulator against CAPE on held-out test motions: per test sequence a row of frames as
    simulated (cloth blue) and a row as CAPE decodes them from the middle frame's code and each
    frame's pose (cloth coloured by its per-vertex error, white 0 → red ≥ 20 mm)."""
    bundle = load_bundle(bundle_dir)
    test = read_dataset(data_dir, "test")
    body, dec = bundle.body, Decoder(bundle)
    seqs = np.asarray(test.seq)[:repeat_rows(test)[1]]  # not the repeats (make eval's noise floor)
    ids = np.unique(seqs)
    motion = motion_inputs(bundle, test, len(seqs))
    meshes, colours, labels = [], [], []
    names = test.meta.get("phases", {}).get("test", {}).get("sequences", [])
    for sid in ids[np.linspace(0, len(ids) - 1, n_sequences).astype(int)]:
        rows = np.flatnonzero(seqs == sid)
        k0 = rows[len(rows) // 2]
        mu, _ = encode(bundle, np.asarray(test.disp[k0:k0 + 1], np.float32))
        pick = rows[np.linspace(0, len(rows) - 1, n_frames).astype(int)]
        gt = np.asarray(test.disp[pick], np.float32)
        rec = dec.decode(np.repeat(mu, len(pick), 0), _pose126(test.rot[pick]), np.asarray(test.clo_label[pick], np.float32),
                         motion=None if motion is None else motion[pick])
        name = names[int(sid)] if int(sid) < len(names) else f"sequence {int(sid)}"
        for who, D in (("simulator", gt), ("CAPE", rec)):
            for j, k in enumerate(pick):
                meshes.append((posed(body, D[j], test.rot[k]), body.faces))
                err = np.linalg.norm(rec[j] - gt[j], axis=-1) * 1000 if who == "CAPE" else None
                colours.append(garment_colours(D[j] if who == "simulator" else np.maximum(np.abs(D[j]), np.abs(gt[j])), err))
                labels.append((f"{who} · {name.split('_', 1)[-1]} · " if j == 0 else f"{who} ") + f"{k - k0:+d}")
    render_coloured(meshes, colours, labels, out_png, rows=2 * n_sequences, size=(n_frames * 420, 2 * n_sequences * 640))


def render_samples(bundle_dir: str, data_dir: str, out_png: str, n_seeds: int = 5, n_draw: int = 40) -> None:
    """The style code at work: one test pose (and its motion), each outfit (rows) with ``n_seeds``
    codes z ~ N(0, I), ordered from tight to loose: of ``n_draw`` codes, those at evenly spaced
    ranks of the mean garment displacement."""
    bundle = load_bundle(bundle_dir)
    test = read_dataset(data_dir, "test")
    body, dec = bundle.body, Decoder(bundle)
    k = repeat_rows(test)[1] // 3  # a frame of the split's own sequences (not of the repeats after them)
    motion = motion_inputs(bundle, test, k + 1)
    Z = np.stack([sample_z(3000 + j, bundle.latent_size) for j in range(n_draw)])
    meshes, colours, labels = [], [], []
    for o, name in enumerate(bundle.outfits):
        oh = np.zeros((n_draw, len(bundle.outfits)), np.float32)
        oh[:, o] = 1
        S = dec.decode(Z, np.repeat(_pose126(test.rot[k:k + 1]), n_draw, 0), oh,
                       motion=None if motion is None else np.repeat(motion[k:k + 1], n_draw, 0))
        size = np.linalg.norm(S, axis=-1)
        loose = np.array([m[m > 1e-4].mean() if (m > 1e-4).any() else 0.0 for m in size])
        for j in np.argsort(loose)[np.linspace(0, n_draw - 1, n_seeds).astype(int)]:
            meshes.append((posed(body, S[j], test.rot[k]), body.faces))
            colours.append(garment_colours(S[j]))
            labels.append(f"{name} · seed {3000 + j} · {loose[j] * 1000:.0f} mm")
    render_coloured(meshes, colours, labels, out_png, rows=len(bundle.outfits), size=(n_seeds * 380, len(bundle.outfits) * 620))


def render_dynamics(bundle_dir: str, data_dir: str, out_png: str, n_frames: int = 5) -> dict:
    """The same motion at Dynamics 0 and 1 against the simulator: the test sequence whose
    simulated cloth moves most between frames, ``n_frames`` frames of it, rows simulator /
    Dynamics 1 / Dynamics 0, decoded from its middle frame's code; the cloth of the Dynamics 1 row
    coloured by what the dynamics add (white 0 → red ≥ 20 mm), the others in the plain cloth
    colour (Dynamics 0 lacks what the map shows). Returns what it showed."""
    bundle = load_bundle(bundle_dir)
    if bundle.motion is None:
        raise SystemExit(f"{bundle_dir}: the bundle has no motion input")
    test = read_dataset(data_dir, "test")
    body, dec = bundle.body, Decoder(bundle)
    seqs = np.asarray(test.seq)[:repeat_rows(test)[1]]  # not the repeats (make eval's noise floor)
    motion = motion_inputs(bundle, test, len(seqs))
    best, pick_sid = -1.0, None
    for sid in np.unique(seqs):  # the sequence with the most frame-to-frame cloth motion
        rows = np.flatnonzero(seqs == sid)
        D = np.asarray(test.disp[rows[0]:rows[-1] + 1:2], np.float32)
        v = float(np.linalg.norm(np.diff(D, axis=0), axis=-1).mean())
        if v > best:
            best, pick_sid = v, sid
    rows = np.flatnonzero(seqs == pick_sid)
    k0 = rows[len(rows) // 2]
    mu, _ = encode(bundle, np.asarray(test.disp[k0:k0 + 1], np.float32))
    pick = rows[np.linspace(len(rows) // 4, len(rows) - 1, n_frames).astype(int)]
    gt = np.asarray(test.disp[pick], np.float32)
    args = (np.repeat(mu, len(pick), 0), _pose126(test.rot[pick]), np.asarray(test.clo_label[pick], np.float32))
    d1 = dec.decode(*args, motion=motion[pick], dynamics=1.0)
    d0 = dec.decode(*args, motion=motion[pick], dynamics=0.0)
    added = np.linalg.norm(d1 - d0, axis=-1) * 1000
    names = test.meta.get("phases", {}).get("test", {}).get("sequences", [])
    name = names[int(pick_sid)] if int(pick_sid) < len(names) else f"sequence {int(pick_sid)}"
    meshes, colours, labels = [], [], []
    for who, D in (("simulator", gt), ("Dynamics 1", d1), ("Dynamics 0", d0)):
        for j, k in enumerate(pick):
            meshes.append((posed(body, D[j], test.rot[k]), body.faces))
            colours.append(garment_colours(D[j], added[j] if who == "Dynamics 1" else None))
            labels.append((f"{who} · {name.split('_', 1)[-1]} · " if j == 0 else f"{who} ") + f"frame {k - rows[0]}")
    render_coloured(meshes, colours, labels, out_png, rows=3, size=(n_frames * 420, 3 * 640))
    cloth = np.abs(gt).max(axis=(0, 2)) > 1e-4
    return {"sequence": name, "frames": [int(k - rows[0]) for k in pick],
            "dynamic_part_mm": float(added[:, cloth].mean()), "dynamic_part_max_mm": float(added.max())}
