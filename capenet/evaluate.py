"""Evaluate a model bundle on a dataset's held-out test split, as in the paper (``make eval``).

    python -m capenet.evaluate --bundle models/cape-anny-default --data data/synthetic \\
        [--coma runs/coma/best.pt] [--out eval] [--doc docs/evaluation.md]

* Auto-encoding: per-vertex Euclidean error (mm) of encode → decode with the frame's own pose
  and outfit, for the bundle (its ONNX networks, as shipped), PCA with the same latent size (fit
  on the training split) and the unconditioned CoMA-style mesh autoencoder (if given).
* Pose dependence (supplementary S3.2): per test sequence, encode one frame (the middle one),
  decode every frame from its own pose; against reusing that frame's displacements on every
  frame (the rigid "rig-and-skin" baseline).
* Samples: for random z, the fraction of garment vertices pushed inside the body and the spread
  of displacements across samples.
* Label adherence: for z ~ N(0, I) (100 seeds × each outfit), whether the outfit label decides
  the garment: forearms clothed only for long sleeves, shins only for long legs
  (:func:`follows_label`); the same rule on the test split's ground truth.

The headline error is over the clothing vertices (every vertex some garment of the data covers,
the analogue of the official code's 3,627 SMPL vertices); the all-vertex number comes second.
Writes ``<out>/report.json``, pictures under ``docs/images/`` and the results section of
``docs/evaluation.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from cape_addon.core.body import Body, pose_features
from cape_addon.core.bundle import load_bundle, write_manifest
from cape_addon.core.geometry import vertex_normals
from cape_addon.core.runtime import Decoder, encode, sample_z

from .data.layout import coverage, read_dataset, recorded_clothing
from .data.simulated import SAME_POSE_GAP, SAME_POSE_TOL, same_pose_pairs
from .pictures import garment_colours, posed, render_coloured

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _pose126(rot: np.ndarray) -> np.ndarray:
    """(N, 216) packed local rotations → (N, 126) float32 decoder pose condition."""
    return pose_features(np.asarray(rot).reshape(len(rot), 24, 3, 3))


#: a region counts as clothed where more than half its vertices are displaced by more than this (m)
CLOTHED_MM = 2.0
ADHERENCE_SEEDS = 100


def clothing_vertices(*phases, data_dir: str | None = None) -> tuple[np.ndarray, str]:
    """(V,) bool clothing vertices and where they come from: the set the dataset names (e.g. the
    official CAPE file, :func:`capenet.data.layout.recorded_clothing`), else every vertex some
    garment of the given packed phases covers."""
    named = recorded_clothing(data_dir, phases[0].disp.shape[1]) if data_dir else None
    if named is not None:
        return named, "dataset"
    return np.any([coverage(p.disp, np.asarray(p.clo_label).argmax(1), p.clo_label.shape[1]).any(0) for p in phases], axis=0), "coverage"


def adherence_regions(train, outfits) -> dict[str, np.ndarray]:
    """The vertices that tell sleeve and leg length apart (from the training split): ``forearms``
    are clothed in most frames of every long-sleeved outfit and in almost none of the
    short-sleeved ones; ``shins`` likewise for the legs. (V,) bool each."""
    labels = np.asarray(train.clo_label).argmax(1)
    most = coverage(train.disp, labels, len(outfits), threshold=CLOTHED_MM / 1000, frequency=0.5)
    rare = coverage(train.disp, labels, len(outfits), threshold=CLOTHED_MM / 1000, frequency=0.05)
    long_s = [k for k, n in enumerate(outfits) if n.startswith("long")]
    long_l = [k for k, n in enumerate(outfits) if n.endswith("long")]
    short_s = [k for k in range(len(outfits)) if k not in long_s]
    short_l = [k for k in range(len(outfits)) if k not in long_l]
    return {"forearms": most[long_s].all(0) & ~rare[short_s].any(0), "shins": most[long_l].all(0) & ~rare[short_l].any(0)}


def follows_label(disp: np.ndarray, outfit_idx: np.ndarray, regions: dict, outfits) -> np.ndarray:
    """(N,) bool: whether displacements (N, V, 3) metres show the garment their outfit label
    (N,) says: forearms clothed exactly for long sleeves, shins exactly for long legs (a region
    is clothed where more than half its vertices move by more than :data:`CLOTHED_MM`)."""
    mag = np.linalg.norm(disp, axis=-1) * 1000
    ok = np.ones(len(disp), bool)
    for region, long_ in (("forearms", lambda n: n.startswith("long")), ("shins", lambda n: n.endswith("long"))):
        if not regions[region].any():
            continue
        clothed = (mag[:, regions[region]] > CLOTHED_MM).mean(1) > 0.5
        ok &= clothed == np.array([long_(outfits[k]) for k in outfit_idx])
    return ok


def _adherence_summary(ok: np.ndarray, idx: np.ndarray, outfits) -> dict:
    return {"overall": float(ok.mean()), "per_outfit": {n: float(ok[idx == k].mean()) for k, n in enumerate(outfits) if (idx == k).any()},
            "samples": int(len(ok))}


def _stats(err_mm: np.ndarray) -> dict:
    e = err_mm.ravel()
    return {"ae_mean_mm": float(e.mean()), "ae_sd_mm": float(e.std()), "ae_median_mm": float(np.median(e))}


class PCA:
    """Linear baseline: the mean and the top-k principal directions of training displacements."""

    def __init__(self, disp_train: np.ndarray, k: int, max_frames: int = 8000, seed: int = 0):
        import torch

        idx = np.sort(np.random.default_rng(seed).choice(len(disp_train), min(max_frames, len(disp_train)), replace=False))
        X = torch.from_numpy(np.asarray(disp_train[idx], np.float32).reshape(len(idx), -1))
        self.mean = X.mean(0)
        torch.manual_seed(seed)
        _, _, Vt = torch.svd_lowrank(X - self.mean, q=k + 12, niter=6)
        self.basis = Vt[:, :k].T.contiguous()  # (k, D)

    def reconstruct(self, disp: np.ndarray) -> np.ndarray:
        import torch

        X = torch.from_numpy(np.asarray(disp, np.float32).reshape(len(disp), -1)) - self.mean
        return ((X @ self.basis.T) @ self.basis + self.mean).numpy().reshape(disp.shape)


def motion_inputs(bundle, phase, n: int) -> np.ndarray | None:
    """(n, size) the motion window of each of the first ``n`` frames of a packed phase
    (:func:`cape_addon.core.conditioning.condition_sequence` over each sequence, at the dataset's
    fps), or None for a pose-only bundle."""
    from cape_addon.core.conditioning import condition_sequence

    if bundle.motion is None:
        return None
    fps = float(phase.meta.get("fps", 30.0))
    seq = np.asarray(phase.seq[:n])
    out = np.zeros((n, bundle.motion.size), np.float32)
    for sid in np.unique(seq):
        rows = np.flatnonzero(seq == sid)
        rot = np.asarray(phase.rot[rows[0]:rows[-1] + 1], np.float64).reshape(-1, 24, 3, 3)
        out[rows] = condition_sequence(bundle, rot, np.asarray(phase.trans[rows[0]:rows[-1] + 1]), fps)["motion"]
    return out


def same_pose_frames(pose: np.ndarray) -> np.ndarray:
    """(T,) bool: the frames of a sequence (pose features (T, 126)) that revisit a pose of it
    (:func:`capenet.data.simulated.same_pose_pairs`, the rule of ``quasi_static``)."""
    out = np.zeros(len(pose), bool)
    out[same_pose_pairs(pose)[0]] = True
    return out


def fold_measure(disp: np.ndarray, neighbours, garment: np.ndarray) -> float:
    """Folds: the mean norm (mm) of the uniform mesh Laplacian of displacement fields (B, V, 3)
    (each vertex's displacement minus its neighbours' mean) over the ``garment`` vertices (V,)."""
    d = np.asarray(disp, np.float64)
    lap = d - np.stack([neighbours @ x for x in d])
    return float(np.linalg.norm(lap[:, garment], axis=-1).mean() * 1000)


def uniform_neighbours(faces: np.ndarray, n: int):
    """(n, n) sparse row-normalised adjacency: the mean over each vertex's mesh neighbours."""
    import scipy.sparse as sp

    from .mesh.hierarchy import adjacency

    A = adjacency(faces, n)
    return sp.diags(1.0 / np.maximum(np.asarray(A.sum(1)).ravel(), 1)) @ A


def style_spread(dec, bundle, train, test, pose, outfit, frames, garment, n_samples: int = 24,
                 motion=None) -> dict:
    """Style: per test frame (pose and outfit), the sd across prior samples of z against the sd
    across the data's garments of that outfit at the nearest poses (each training sequence of
    the outfit contributes its frame nearest in pose features: one garment instance each).
    Both are the mean over the garment vertices of the per-vertex sd (root of the summed
    per-coordinate variances), mm."""
    tr_pose = _pose126(train.rot)
    tr_out = np.asarray(train.clo_label).argmax(1)
    tr_seq = np.asarray(train.seq)
    samp, data = [], []
    for k in frames:
        o = int(outfit[k].argmax())
        Z = np.stack([sample_z(3000 + j, bundle.latent_size) for j in range(n_samples)])
        m = None if motion is None else np.repeat(motion[k:k + 1], n_samples, 0)
        S = dec.decode(Z, np.repeat(pose[k:k + 1], n_samples, 0), np.repeat(outfit[k:k + 1], n_samples, 0), motion=m)
        samp.append(np.sqrt(S.var(0).sum(-1))[garment].mean() * 1000)
        picks = []
        for sid in np.unique(tr_seq[tr_out == o]):
            rows = np.flatnonzero(tr_seq == sid)
            picks.append(rows[np.argmin(np.linalg.norm(tr_pose[rows] - pose[k], axis=1))])
        D = np.asarray(train.disp[np.sort(picks)], np.float64)
        data.append(np.sqrt(D.var(0).sum(-1))[garment].mean() * 1000)
    return {"samples_sd_mm": float(np.mean(samp)), "data_sd_mm": float(np.mean(data)), "frames": len(frames),
            "n_samples": n_samples, "ratio": float(np.mean(samp) / max(np.mean(data), 1e-9))}


def evaluate(bundle_dir: str, data_dir: str, coma_ckpt: str | None = None, batch: int = 16, n_frames: int = 0,
             n_samples: int = 24, threads: int = 0, log=print) -> dict:
    t0 = time.time()
    bundle = load_bundle(bundle_dir)
    test = read_dataset(data_dir, "test")
    train = read_dataset(data_dir, "train")
    body = Body.load(os.path.join(data_dir, "body.npz"))
    if body.topology_hash != bundle.manifest["topology_hash"]:
        raise SystemExit(f"{data_dir}: its body's topology differs from the bundle's; evaluate on the bundle's own data")
    N = len(test) if not n_frames else min(n_frames, len(test))
    idx = np.arange(N)
    pose = _pose126(test.rot[:N])
    outfit = np.asarray(test.clo_label[:N], np.float32)
    dec = Decoder(bundle, threads=threads, max_batch=batch)
    motion = motion_inputs(bundle, test, N)
    mo = (lambda rows: None) if motion is None else (lambda rows: motion[rows])  # noqa: E731
    pca = PCA(train.disp, bundle.latent_size)
    coma = None
    if coma_ckpt and os.path.isfile(coma_ckpt):
        import torch

        from .checkpoint import load_checkpoint
        from .mesh import HIERARCHY_CACHE, cached_hierarchy

        hier = cached_hierarchy(body.vertices, body.faces, HIERARCHY_CACHE)
        coma, _ = load_checkpoint(coma_ckpt, hier)
    err = {"cape": [], "pca": [], "coma": [], "dynamics_zero": []}
    neighbours = uniform_neighbours(body.faces, body.n_vertices)
    garment = np.abs(np.asarray(test.disp[:N])).max(axis=(0, 2)) > 1e-4  # vertices some test garment covers
    folds = {"simulator": [], "reconstruction": []}
    for s in range(0, N, batch):
        e = min(N, s + batch)
        gt = np.asarray(test.disp[s:e], np.float32)
        mu, _ = encode(bundle, gt, threads=threads)
        rec = dec.decode(mu, pose[s:e], outfit[s:e], motion=mo(slice(s, e)))
        err["cape"].append(np.linalg.norm(rec - gt, axis=-1))
        if motion is not None:
            rec0 = dec.decode(mu, pose[s:e], outfit[s:e], motion=mo(slice(s, e)), dynamics=0.0)
            err["dynamics_zero"].append(np.linalg.norm(rec0 - gt, axis=-1))
        folds["simulator"].append(fold_measure(gt, neighbours, garment))
        folds["reconstruction"].append(fold_measure(rec, neighbours, garment))
        err["pca"].append(np.linalg.norm(pca.reconstruct(gt) - gt, axis=-1))
        if coma is not None:
            import torch

            with torch.no_grad():
                r, _, _ = coma(torch.from_numpy(gt))
            err["coma"].append(np.linalg.norm(r.numpy() - gt, axis=-1))
        log(f"auto-encoding {e}/{N}")
    report = {"bundle": bundle.name, "data": os.path.relpath(os.path.abspath(data_dir), ROOT), "test_frames": int(N),
              "splits": splits_of(data_dir)}
    # where the error sits: the clothing vertices (some garment of the data covers them: the
    # headline), vertices some test garment covers vs bare skin (zero displacement)
    clothing, report["clothing_source"] = clothing_vertices(train, test, data_dir=data_dir)
    covered = np.zeros(bundle.vertex_count, bool)
    for s in range(0, N, 256):
        covered |= np.abs(np.asarray(test.disp[s:min(N, s + 256)])).max(axis=(0, 2)) > 1e-4
    for k, v in err.items():
        if v:
            e = np.concatenate(v) * 1000
            part = lambda m: float(e[:, m].mean()) if m.any() else None  # noqa: E731
            report[k] = dict(_stats(e), ae_clothing_mm=part(clothing), ae_covered_mm=part(covered), ae_bare_mm=part(~covered))
    report["clothing_vertices"] = int(clothing.sum())
    report["covered_vertices"] = int(covered.sum())
    # pose dependence: one frame's code decoded with every frame's pose (and motion), vs that frame reused
    seqs = np.asarray(test.seq[:N])
    pd = {"cape": [], "cape_anchored": [], "rigid": []}
    if motion is not None:
        pd["dynamics_zero"] = []
    pd_cloth = {k: [] for k in pd}
    offsets = []  # frames between each decoded frame and its sequence's encoded frame
    same_pose: dict[str, list] = {}
    for sid in np.unique(seqs):
        rows = idx[seqs == sid]
        if len(rows) < 3:
            continue
        k0 = rows[len(rows) // 2]
        g0 = np.asarray(test.disp[k0:k0 + 1], np.float32)
        mu, _ = encode(bundle, g0, threads=threads)
        rec = dec.decode(mu, pose[rows], outfit[rows], motion=mo(rows))
        gt = np.asarray(test.disp[rows[0]:rows[-1] + 1], np.float32)
        # anchored: the encoded frame's true garment plus CAPE's pose-dependent change
        anchored = g0 + (rec - rec[rows == k0])
        cloth = np.abs(gt).max(axis=(0, 2)) > 1e-4
        offsets.append(np.abs(rows - k0))
        preds = [("cape", rec), ("cape_anchored", anchored), ("rigid", np.broadcast_to(g0, gt.shape))]
        if motion is not None:
            preds.append(("dynamics_zero", dec.decode(mu, pose[rows], outfit[rows], motion=mo(rows), dynamics=0.0)))
        # the frames that revisit a pose of their sequence (quasi_static's pairs): what a pose-only
        # model must get wrong on one of the two, and motion can tell apart
        same = same_pose_frames(pose[rows])
        if same.any():
            for key, pred in preds:
                if key in ("cape", "dynamics_zero"):
                    e = np.linalg.norm(pred[same] - gt[same], axis=-1)[:, cloth]
                    same_pose.setdefault(key, []).append(e.mean(1))
        for key, pred in preds:
            e = np.linalg.norm(pred - gt, axis=-1)
            pd[key].append(e.mean(1))
            pd_cloth[key].append(e[:, cloth].mean(1))
    mm = lambda v: float(np.concatenate(v).mean() * 1000)  # noqa: E731
    report["cape"]["posedep_mean_mm"] = mm(pd["cape"])
    report["cape"]["posedep_garment_mm"] = mm(pd_cloth["cape"])
    report["cape"]["posedep_anchored_mean_mm"] = mm(pd["cape_anchored"])
    report["cape"]["posedep_anchored_garment_mm"] = mm(pd_cloth["cape_anchored"])
    report["rigid"] = {"posedep_mean_mm": mm(pd["rigid"]), "posedep_garment_mm": mm(pd_cloth["rigid"])}
    if same_pose:
        report["same_pose_pairs"] = {"frames": int(sum(len(v) for v in same_pose["cape"])),
                                     **{f"{k}_garment_mm": mm(v) for k, v in same_pose.items()},
                                     "rule": f"frames at least {SAME_POSE_GAP} apart in a sequence whose pose features differ "
                                             f"by less than {SAME_POSE_TOL} (docs/training-data.md)"}
    if "dynamics_zero" in pd:
        report["dynamics_zero"]["posedep_mean_mm"] = mm(pd["dynamics_zero"])
        report["dynamics_zero"]["posedep_garment_mm"] = mm(pd_cloth["dynamics_zero"])
    report["posedep_sequences"] = len(pd["cape"])
    off = np.concatenate(offsets) if offsets else np.zeros(0, int)
    by = {"offset_frames": sorted(int(o) for o in np.unique(off) if (off == o).sum() >= len(offsets))}  # offsets the sequences reach
    for key, v in pd_cloth.items():
        e = np.concatenate(v) * 1000 if v else np.zeros(0)
        by[key] = [float(e[off == o].mean()) for o in by["offset_frames"]]
    report["posedep_garment_by_offset_mm"] = by
    # samples: validity and diversity
    normals = vertex_normals(body.vertices, body.faces)
    garment = np.abs(np.asarray(test.disp[: min(N, 200)])).max(axis=(0, 2)) > 1e-4  # vertices any garment covers
    rng = np.random.default_rng(0)
    picks = rng.choice(N, min(8, N), replace=False)
    inside, spread, folds["samples"] = [], [], []
    for k in picks:
        Z = np.stack([sample_z(1000 + j, bundle.latent_size) for j in range(n_samples)])
        m = None if motion is None else np.repeat(motion[k:k + 1], n_samples, 0)
        S = dec.decode(Z, np.repeat(pose[k:k + 1], n_samples, 0), np.repeat(outfit[k:k + 1], n_samples, 0), motion=m)
        folds["samples"].append(fold_measure(S, neighbours, garment))
        dn = np.einsum("svk,vk->sv", S, normals)
        inside.append((dn[:, garment] < -1e-3).mean())
        spread.append(S.std(0).mean() * 1000)
    # the outfit label against the code: z ~ N(0, I), each seed with every outfit, on test poses
    names = list(bundle.outfits)
    regions = adherence_regions(train, names)
    seeds = ADHERENCE_SEEDS
    Z = np.stack([sample_z(2000 + j, bundle.latent_size) for j in range(seeds)])
    frames = np.linspace(0, N - 1, seeds).astype(int)
    ok, oidx, raw_inside = [], [], []
    for k, name in enumerate(names):
        oh = np.zeros((seeds, len(names)), np.float32)
        oh[:, k] = 1
        S = dec.decode(Z, pose[frames], oh, motion=None if motion is None else motion[frames])
        ok.append(follows_label(S, np.full(seeds, k), regions, names))
        oidx.append(np.full(seeds, k))
        dn = np.einsum("svk,vk->sv", S, normals)
        raw_inside.append((dn[:, clothing] < -1e-3).mean(1))
    gt_idx = np.asarray(test.clo_label[:N]).argmax(1)
    gt_ok = np.concatenate([follows_label(np.asarray(test.disp[s:min(N, s + 256)]), gt_idx[s:s + 256], regions, names)
                            for s in range(0, N, 256)])
    report["label_adherence"] = {"model": _adherence_summary(np.concatenate(ok), np.concatenate(oidx), names),
                                 "ground_truth": _adherence_summary(gt_ok, gt_idx, names),
                                 "seeds": seeds, "clothed_threshold_mm": CLOTHED_MM,
                                 "region_vertices": {k: int(v.sum()) for k, v in regions.items()}}
    report["samples"] = {"inside_fraction": float(np.mean(inside)), "spread_mm": float(np.mean(spread)),
                         "n_samples": n_samples, "inside_threshold_mm": 1.0,
                         "inside_raw_fraction": float(np.mean(np.concatenate(raw_inside))),
                         "inside_raw_samples": int(seeds * len(names))}
    report["folds"] = {k: float(np.mean(v)) for k, v in folds.items()}
    report["folds"]["measure"] = "mean norm of the uniform mesh Laplacian of the displacements, garment vertices (mm)"
    report["style"] = style_spread(dec, bundle, train, test, pose, outfit, picks, garment, n_samples, motion)
    report["checks"] = checks(report)
    report["seconds"] = round(time.time() - t0, 1)
    return report


#: the targets of the model (docs/evaluation.md): CAPE's clothing-vertex auto-encoding error this
#: fraction below PCA's; its pose-dependence error this fraction below the rigid baseline's from
#: POSEDEP_FROM frames' distance on; label adherence and raw inside fraction bounds
TARGETS = {"ae_below_pca": 0.15, "posedep_below_rigid": 0.30, "posedep_from_frames": 10, "label_adherence": 0.97,
           "inside_raw": 0.01, "posedep_below_rigid_from": 3, "style_share": 0.7, "folds_share": 0.7}


def posedep_from(report: dict, frames: int = TARGETS["posedep_from_frames"]) -> dict | None:
    """Mean garment-vertex pose-dependence error (mm) over offsets ≥ ``frames`` from the encoded
    frame, for CAPE and rigid; None where the sequences are too short."""
    by = report["posedep_garment_by_offset_mm"]
    sel = [i for i, o in enumerate(by["offset_frames"]) if o >= frames]
    if not sel:
        return None
    return {k: float(np.mean([by[k][i] for i in sel])) for k in ("cape", "rigid", "cape_anchored")}


def checks(report: dict) -> dict:
    """The paper's comparisons and the model's targets (:data:`TARGETS`), as booleans."""
    c = report["cape"]
    key = "ae_clothing_mm" if c.get("ae_clothing_mm") is not None else "ae_mean_mm"
    out = {"cape_below_pca": c[key] < report["pca"][key],
           "cape_below_rigid": c["posedep_mean_mm"] < report["rigid"]["posedep_mean_mm"],
           "cape_anchored_below_rigid": c["posedep_anchored_mean_mm"] < report["rigid"]["posedep_mean_mm"],
           "cape_15pct_below_pca_on_clothing": c[key] <= (1 - TARGETS["ae_below_pca"]) * report["pca"][key]}
    if "coma" in report:
        out["cape_below_coma"] = c[key] < report["coma"][key]
    far = posedep_from(report)
    if far:
        out["posedep_30pct_below_rigid_from_10_frames"] = far["cape"] <= (1 - TARGETS["posedep_below_rigid"]) * far["rigid"]
    if "label_adherence" in report:
        out["label_adherence_97pct"] = report["label_adherence"]["model"]["overall"] >= TARGETS["label_adherence"]
    if "inside_raw_fraction" in report.get("samples", {}):
        out["inside_raw_at_most_1pct"] = report["samples"]["inside_raw_fraction"] <= TARGETS["inside_raw"]
    by = report.get("posedep_garment_by_offset_mm")
    if by:
        near = [i for i, o in enumerate(by["offset_frames"]) if o >= TARGETS["posedep_below_rigid_from"]]
        if near:
            out["posedep_below_rigid_at_every_offset_from_3"] = all(by["cape"][i] < by["rigid"][i] for i in near)
        ten = [i for i, o in enumerate(by["offset_frames"]) if o >= TARGETS["posedep_from_frames"]]
        if ten:
            out["posedep_30pct_below_rigid_at_every_offset_from_10"] = all(
                by["cape"][i] <= (1 - TARGETS["posedep_below_rigid"]) * by["rigid"][i] for i in ten)
    if "style" in report:
        out["style_samples_70pct_of_data_spread"] = report["style"]["ratio"] >= TARGETS["style_share"]
    if "folds" in report:
        f = report["folds"]
        out["folds_samples_70pct_of_simulator"] = f["samples"] >= TARGETS["folds_share"] * f["simulator"]
        out["folds_reconstruction_70pct_of_simulator"] = f["reconstruction"] >= TARGETS["folds_share"] * f["simulator"]
    return out


def splits_of(data_dir: str) -> dict:
    """{phase: {"sequences", "frames"}} of a packed dataset (its meta.json, else its arrays)."""
    out = {}
    meta_path = os.path.join(data_dir, "meta.json")
    meta = json.load(open(meta_path)) if os.path.isfile(meta_path) else {}
    for ph in ("train", "val", "test"):
        if not os.path.isfile(os.path.join(data_dir, f"{ph}_pose.npy")):
            continue
        info = meta.get("phases", {}).get(ph, {})
        seq = np.load(os.path.join(data_dir, f"{ph}_seq.npy")) if os.path.isfile(os.path.join(data_dir, f"{ph}_seq.npy")) else None
        frames = info.get("frames", len(np.load(os.path.join(data_dir, f"{ph}_pose.npy"), mmap_mode="r")))
        out[ph] = {"frames": int(frames), "sequences": len(info["sequences"]) if "sequences" in info else
                   (int(len(np.unique(seq))) if seq is not None else None)}
    return out


def render_pictures(bundle_dir: str, data_dir: str, out_png: str, frames=(0, 1, 2), n_samples: int = 2) -> None:
    """Ground truth vs reconstruction vs samples, clothed and posed, one row per test frame."""
    bundle = load_bundle(bundle_dir)
    test = read_dataset(data_dir, "test")
    body = bundle.body
    dec = Decoder(bundle)
    seqs = np.asarray(test.seq)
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
    seqs = np.asarray(test.seq)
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
    k = len(test.pose) // 3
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
    Dynamics 1 / Dynamics 0, decoded from its middle frame's code; the cloth of the model's rows
    coloured by what the dynamics add (white 0 → red ≥ 20 mm). Returns what it showed."""
    bundle = load_bundle(bundle_dir)
    if bundle.motion is None:
        raise SystemExit(f"{bundle_dir}: the bundle has no motion input")
    test = read_dataset(data_dir, "test")
    body, dec = bundle.body, Decoder(bundle)
    seqs = np.asarray(test.seq)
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
            colours.append(garment_colours(D[j], None if who == "simulator" else added[j]))
            labels.append((f"{who} · {name.split('_', 1)[-1]} · " if j == 0 else f"{who} ") + f"frame {k - rows[0]}")
    render_coloured(meshes, colours, labels, out_png, rows=3, size=(n_frames * 420, 3 * 640))
    cloth = np.abs(gt).max(axis=(0, 2)) > 1e-4
    return {"sequence": name, "frames": [int(k - rows[0]) for k in pick],
            "dynamic_part_mm": float(added[:, cloth].mean()), "dynamic_part_max_mm": float(added.max())}


def plot_posedep(report: dict, out_png: str) -> None:
    """Garment-vertex error against the number of frames between a decoded frame and the encoded
    one, for CAPE, CAPE anchored and the rigid baseline (``posedep_garment_by_offset_mm``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = report["posedep_garment_by_offset_mm"]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for key, label, style in (("rigid", "rigid: encoded frame reused", "k--"), ("cape", "CAPE: decoded with each pose", "C0-"),
                              ("cape_anchored", "CAPE anchored", "C1-")):
        ax.plot(by["offset_frames"], by[key], style, label=label)
    ax.set_xlabel("frames from the encoded frame (30 fps)")
    ax.set_ylabel("garment-vertex error (mm)")
    ax.set_title(f"pose dependence on {report['posedep_sequences']} test sequences")
    ax.set_ylim(bottom=0)
    ax.legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(out_png), exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def write_doc(report: dict, doc_path: str, pictures: list[tuple[str, str]], posedep_png: str | None = None) -> None:
    """The results block of ``docs/evaluation.md`` (between the markers), from ``report``;
    ``pictures``: (PNG path, caption) pairs shown after the numbers."""
    c, p, m, r = report["cape"], report["pca"], report.get("coma"), report["rigid"]
    num = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    sp = report.get("splits", {})
    split_txt = ", ".join(f"{ph} {v['frames']:,} frames / {v['sequences']} sequences" for ph, v in sp.items())
    lines = [BEGIN, "", f"`make eval` on `{report['data']}` ({split_txt or str(report['test_frames']) + ' test frames'}), "
             f"bundle `{report['bundle']}`; only the test split is evaluated. Per-vertex Euclidean error in millimetres.", "",
             f"**Clothing vertices** ({report.get('clothing_vertices', 0):,}: "
             + ("the set the dataset names, as the official code measures" if report.get("clothing_source") == "dataset" else
                "every vertex some garment of the data covers, the analogue of the official code's 3,627 SMPL vertices")
             + ") are the headline; all vertices (bare skin included, where "
             "every method is near zero) and the split between the vertices the test garments cover and the bare ones come second.", "",
             "| method | clothing vertices | all vertices (mean ± sd) | median | covered | bare |", "|---|---|---|---|---|---|"]
    row = lambda name, x: (f"| {name} | **{num(x.get('ae_clothing_mm'))}** | {x['ae_mean_mm']:.2f} ± {x['ae_sd_mm']:.2f} | "  # noqa: E731
                           f"{x['ae_median_mm']:.2f} | {num(x.get('ae_covered_mm'))} | {num(x.get('ae_bare_mm'))} |")
    lines.append(row(f"PCA (latent {report.get('latent_size', '')})", p))
    if m:
        lines.append(row("CoMA-style autoencoder (unconditioned)", m))
    z0 = report.get("dynamics_zero")
    lines += [row("**CAPE**", c)] + ([row("CAPE at Dynamics 0 (its pose-only part)", z0)] if z0 else []) + ["",
              "Pose dependence (supplementary S3.2): one frame per test sequence (the middle one) encoded, every frame "
              f"of the sequence decoded from that code and its own pose ({report['posedep_sequences']} sequences). "
              "*Anchored* adds CAPE's predicted pose-dependent change (decoded frame minus decoded encoded frame) to the "
              "encoded frame's true displacements, the way an existing garment is re-posed.", "",
              "| method | all vertices (mm) | garment vertices (mm) | garment, ≥ 10 frames away (mm) |", "|---|---|---|---|"]
    far = posedep_from(report) or {}
    lines += [f"| rigid: that frame's displacements reused on every frame | {r['posedep_mean_mm']:.2f} | {r['posedep_garment_mm']:.2f} | {num(far.get('rigid'))} |",
              f"| CAPE: decoded with each frame's pose | {c['posedep_mean_mm']:.2f} | {c['posedep_garment_mm']:.2f} | {num(far.get('cape'))} |",
              f"| CAPE anchored: that frame + CAPE's pose-dependent change | {c['posedep_anchored_mean_mm']:.2f} | "
              f"{c['posedep_anchored_garment_mm']:.2f} | {num(far.get('cape_anchored'))} |"]
    if z0 and "posedep_mean_mm" in z0:
        by = report["posedep_garment_by_offset_mm"]
        sel = [i for i, o in enumerate(by["offset_frames"]) if o >= TARGETS["posedep_from_frames"]]
        far0 = float(np.mean([by["dynamics_zero"][i] for i in sel])) if sel else None
        lines.append(f"| CAPE at Dynamics 0: decoded with each frame's pose, no motion | {z0['posedep_mean_mm']:.2f} | "
                     f"{z0['posedep_garment_mm']:.2f} | {num(far0)} |")
    lines.append("")
    sp = report.get("same_pose_pairs")
    if sp and "dynamics_zero_garment_mm" in sp:
        lines += [f"Same-pose frames ({sp['frames']} test frames that revisit a pose of their sequence, {sp['rule']}): "
                  f"garment error {sp['cape_garment_mm']:.2f} mm with the motion window against "
                  f"{sp['dynamics_zero_garment_mm']:.2f} mm at Dynamics 0 (decoded from the middle frame's code).", ""]
    fo, st = report.get("folds"), report.get("style")
    if fo:
        lines += [f"Folds ({fo['measure']}): simulator {fo['simulator']:.3f}, reconstructions {fo['reconstruction']:.3f} "
                  f"({100 * fo['reconstruction'] / fo['simulator']:.0f} %), samples {fo['samples']:.3f} "
                  f"({100 * fo['samples'] / fo['simulator']:.0f} %).", ""]
    if st:
        lines += [f"Style (at {st['frames']} test poses): the sd across {st['n_samples']} prior samples is "
                  f"{st['samples_sd_mm']:.2f} mm; across the data's garments of the same outfit at the nearest poses "
                  f"{st['data_sd_mm']:.2f} mm ({100 * st['ratio']:.0f} %; mean over garment vertices of the per-vertex sd).", ""]
    if posedep_png:
        lines += [f"![pose dependence]({os.path.relpath(posedep_png, os.path.dirname(doc_path))})", "",
                  "*Error on the garment vertices against the distance in frames from the encoded frame: the rigid copy is "
                  "exact at the encoded frame and drifts as the pose moves away; CAPE pays its auto-encoding error there "
                  "and follows the pose.*", ""]
    smp = report["samples"]
    lines += [f"Samples (random z, {smp['n_samples']} per pose): spread across samples {smp['spread_mm']:.2f} mm (mean per-vertex "
              f"standard deviation); {100 * smp['inside_fraction']:.2f} % of garment vertices more than "
              f"{smp['inside_threshold_mm']:.0f} mm inside the body."]
    if "inside_raw_fraction" in smp:
        lines[-1] += (f" Raw network output over {smp['inside_raw_samples']} samples (z ~ N(0, I), each outfit, before Keep "
                      f"Outside): {100 * smp['inside_raw_fraction']:.2f} % of clothing vertices more than 1 mm inside.")
    lines.append("")
    la = report.get("label_adherence")
    if la:
        names = list(la["model"]["per_outfit"])
        lines += [f"Label adherence ({la['seeds']} seeds × {len(names)} outfits, z ~ N(0, I), on test poses): a sample follows "
                  f"its label when its forearms ({la['region_vertices']['forearms']} vertices) are clothed exactly for long sleeves "
                  f"and its shins ({la['region_vertices']['shins']}) exactly for long legs (clothed: more than half the region's "
                  f"vertices displaced by more than {la['clothed_threshold_mm']:.0f} mm).", "",
                  "| | all | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
        for who, key in (("CAPE samples", "model"), ("ground truth (test frames)", "ground_truth")):
            d = la[key]
            lines.append(f"| {who} | {100 * d['overall']:.1f} % | " + " | ".join(
                f"{100 * d['per_outfit'][n]:.1f} %" if n in d["per_outfit"] else "–" for n in names) + " |")
        lines.append("")
    said = {"cape_below_pca": "CAPE's auto-encoding error (clothing vertices) is below PCA's",
            "cape_15pct_below_pca_on_clothing": "CAPE's auto-encoding error (clothing vertices) is at least 15 % below PCA's",
            "cape_below_coma": "CAPE's auto-encoding error (clothing vertices) is below the CoMA-style autoencoder's",
            "cape_below_rigid": "CAPE decoded from each pose is below the rigid baseline (all vertices)",
            "cape_anchored_below_rigid": "CAPE anchored is below the rigid baseline (all vertices)",
            "posedep_30pct_below_rigid_from_10_frames": "CAPE decoded from each pose is at least 30 % below rigid on garment vertices, from 10 frames' distance on",
            "label_adherence_97pct": "the outfit label decides the garment in at least 97 % of samples",
            "inside_raw_at_most_1pct": "at most 1 % of clothing vertices of raw samples more than 1 mm inside the body",
            "posedep_below_rigid_at_every_offset_from_3": "CAPE decoded from each frame is below rigid at every distance ≥ 3 frames (garment vertices)",
            "posedep_30pct_below_rigid_at_every_offset_from_10": "... and at least 30 % below it at every distance ≥ 10 frames",
            "style_samples_70pct_of_data_spread": "prior samples spread at least 70 % as much as the data's garments",
            "folds_samples_70pct_of_simulator": "samples keep at least 70 % of the simulator's folds",
            "folds_reconstruction_70pct_of_simulator": "reconstructions keep at least 70 % of the simulator's folds"}
    lines += ["Against the paper's claims and the model's targets:", ""]
    lines += [f"- {said.get(k, k)}: **{'yes' if v else 'no'}**" for k, v in checks(report).items()]
    lines += [""]
    for pic, caption in pictures:
        lines += [f"![{os.path.splitext(os.path.basename(pic))[0]}]({os.path.relpath(pic, os.path.dirname(doc_path))})", "",
                  f"*{caption}*", ""]
    lines += [END]
    block = "\n".join(lines)
    text = open(doc_path).read() if os.path.isfile(doc_path) else "# Evaluation\n\n" + BEGIN + "\n" + END + "\n"
    if BEGIN in text and END in text:
        a, b = text.index(BEGIN), text.index(END) + len(END)
        text = text[:a] + block + text[b:]
    else:
        text += "\n" + block + "\n"
    with open(doc_path, "w") as fh:
        fh.write(text)


def record_in_bundle(bundle_dir: str, report: dict) -> None:
    """The evaluation's headline numbers in the bundle manifest, ``metrics.eval`` (mm)."""
    import datetime

    b = load_bundle(bundle_dir, check_networks=False)
    m = dict(b.manifest)
    m["metrics"] = dict(m.get("metrics") or {}, eval={
        "data": report["data"], "test_frames": report["test_frames"], "date": datetime.date.today().isoformat(),
        "cape": report["cape"], "pca": report["pca"], "rigid": report["rigid"],
        **({"coma": report["coma"]} if "coma" in report else {}), "samples": report["samples"], "checks": report["checks"],
        "clothing_vertices": report.get("clothing_vertices"), "splits": report.get("splits"),
        "label_adherence": {k: report["label_adherence"][k]["overall"] for k in ("model", "ground_truth")}
        if "label_adherence" in report else None})
    write_manifest(bundle_dir, m)
    load_bundle(bundle_dir, check_networks=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="evaluate a bundle on a dataset's test split")
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--data", default=os.path.join(ROOT, "data", "synthetic"))
    ap.add_argument("--coma", default=os.path.join(ROOT, "runs", "coma", "best.pt"))
    ap.add_argument("--out", default=os.path.join(ROOT, "eval"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "evaluation.md"))
    ap.add_argument("--frames", type=int, default=0, help="evaluate only the first N test frames")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--no-bundle-metrics", dest="bundle_metrics", action="store_false",
                    help="do not record the results in the bundle's manifest (metrics.eval)")
    a = ap.parse_args(argv)
    rep = evaluate(a.bundle, a.data, a.coma, n_frames=a.frames, log=lambda s: print(s, end="\r", flush=True))
    rep["latent_size"] = load_bundle(a.bundle).latent_size
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "report.json"), "w") as fh:
        json.dump(rep, fh, indent=2, sort_keys=True)
    if a.bundle_metrics:
        record_in_bundle(a.bundle, rep)
    pics, posedep_png = [], None
    if not a.no_pictures:
        images = os.path.join(os.path.dirname(a.doc), "images")
        pic = os.path.join(images, "side_by_side.png")
        render_side_by_side(a.bundle, a.data, pic)
        pics.append((pic, "Held-out test motions (motion types never trained on): rows alternate the simulator and CAPE. "
                          "CAPE decodes every frame from the middle frame's code and that frame's pose; its cloth is "
                          "coloured by the per-vertex error (white 0 → red ≥ 20 mm). Labels: frames from the encoded one."))
        pic = os.path.join(images, "evaluation.png")
        render_pictures(a.bundle, a.data, pic)
        pics.append((pic, "Rows: test frames; columns: ground truth, reconstruction, two samples; posed with the body's skinning."))
        pic = os.path.join(images, "samples.png")
        render_samples(a.bundle, a.data, pic)
        pics.append((pic, "The style code at work: one test pose, one outfit per row, five codes z ~ N(0, I) per row, "
                          "from tight to loose (of 40 codes, evenly spaced ranks of the mean garment displacement, in the "
                          f"label; spread across codes {rep['samples']['spread_mm']:.1f} mm per vertex)."))
        if load_bundle(a.bundle).motion is not None:
            pic = os.path.join(images, "dynamics.png")
            shown = render_dynamics(a.bundle, a.data, pic)
            pics.append((pic, f"The same held-out motion ({shown['sequence']}) as simulated, and decoded at Dynamics 1 and 0 "
                              "from its middle frame's code: the model's cloth coloured by what the motion window adds "
                              f"(white 0 → red ≥ 20 mm; on average {shown['dynamic_part_mm']:.1f} mm on the garment, "
                              f"at most {shown['dynamic_part_max_mm']:.0f} mm)."))
        posedep_png = os.path.join(images, "posedep.png")
        plot_posedep(rep, posedep_png)
    if a.doc:
        write_doc(rep, a.doc, pics, posedep_png)
    print()
    print(json.dumps(rep, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
