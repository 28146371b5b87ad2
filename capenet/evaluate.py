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
Writes the measurements to ``<out>/report.json``, the pictures of decoded meshes under
``docs/images/`` (:mod:`capenet.evaluate_pictures`, recorded in the report), then the results
section of ``docs/evaluation.md`` and ``posedep.png`` from the report alone
(:mod:`capenet.evaluate_report`; ``python -m capenet.evaluate_report`` writes them again
without measuring).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from cape_addon.core.body import Body, pose_features
from cape_addon.core.bundle import load_bundle, write_manifest
from cape_addon.core.geometry import vertex_normals
from cape_addon.core.runtime import Decoder, encode, sample_z

from .data.layout import coverage, read_dataset, recorded_clothing
from .data.simulated import MEDIAL_MIN, REPEAT_MASS, SAME_POSE_GAP, SAME_POSE_TOL, clip_medial, folded_faces, same_pose_pairs
from .evaluate_report import checks

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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

    def truncated(self, k: int) -> "PCA":
        """The same mean with only the top ``k`` directions (at most this one's)."""
        out = object.__new__(PCA)
        out.mean, out.basis = self.mean, self.basis[:k]
        return out

    def reconstruct(self, disp: np.ndarray) -> np.ndarray:
        """Displacements (B, V, 3) metres projected onto the mean plus the span of the basis."""
        import torch

        X = torch.from_numpy(np.array(disp, np.float32).reshape(len(disp), -1)) - self.mean
        return ((X @ self.basis.T) @ self.basis + self.mean).numpy().reshape(disp.shape)


#: latent sizes at which make eval also scores PCA (:class:`PCALadder`): how large a linear code
#: the auto-encoding target asks for
PCA_LADDER = (18, 24, 30, 40, 60, 80)


class PCALadder:
    """PCA at several latent sizes ``ks`` (each at most the basis size of ``pca``) scored in one
    pass: :meth:`add` takes each batch of frames, :meth:`report` reads the mean error over any
    vertex mask afterwards, so the mask need not be known while the frames are read. The PCA code
    of a frame is the best linear code of its size for the training garments, so the ladder says
    how many linear dimensions a given error takes; :func:`equivalent_latent` reads it."""

    def __init__(self, pca: PCA, ks=PCA_LADDER):
        self.ks = [int(k) for k in ks]
        self.rungs = [pca.truncated(k) for k in self.ks]
        self.sums = None  # (len(ks), V) per-vertex error summed over the frames (m)
        self.n = 0

    def add(self, gt: np.ndarray) -> list[np.ndarray]:
        """Score a batch ``gt`` (B, V, 3) metres; returns each rung's per-vertex errors (B, V) m."""
        errs = [np.linalg.norm(r.reconstruct(gt) - gt, axis=-1) for r in self.rungs]
        sums = np.stack([e.sum(0) for e in errs])
        self.sums = sums if self.sums is None else self.sums + sums
        self.n += len(gt)
        return errs

    def report(self, clothing: np.ndarray) -> dict:
        """{"latent": [k], "ae_clothing_mm": [mm]}: each rung's mean error over the ``clothing``
        vertices (V,) bool of the frames added."""
        mm = self.sums[:, clothing].sum(1) / (self.n * clothing.sum()) * 1000
        return {"latent": list(self.ks), "ae_clothing_mm": [float(v) for v in mm]}


def equivalent_latent(ladder: dict, mm: float) -> float | None:
    """The latent size at which PCA's error on the ladder (:meth:`PCALadder.report`) falls to ``mm``,
    interpolated linearly between its rungs; None outside the ladder's range."""
    ks, e = ladder["latent"], ladder["ae_clothing_mm"]
    for (k0, e0), (k1, e1) in zip(zip(ks, e), zip(ks[1:], e[1:])):
        if e1 <= mm <= e0:
            return float(k0 + (k1 - k0) * (e0 - mm) / (e0 - e1)) if e0 > e1 else float(k0)
    return None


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


def fold_measure(disp: np.ndarray, edges, garment: np.ndarray) -> float:
    """Folds: the mean norm (mm) of the uniform mesh Laplacian of displacement fields (B, V, 3)
    (each vertex's displacement minus its neighbours' mean, :func:`capenet.losses.uniform_laplacian`
    over the mesh ``edges`` (E, 2)) over the ``garment`` vertices (V,)."""
    import torch

    from .losses import uniform_laplacian

    lap = uniform_laplacian(torch.as_tensor(np.asarray(disp, np.float64)), torch.as_tensor(edges))
    return float(lap.norm(dim=-1)[:, garment].mean() * 1000)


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


class TestSplit:
    """What the measurements of :func:`evaluate` read: the bundle and its decoder, the test
    split's first ``n`` frames as decoder inputs (pose features, outfits, motion windows), the
    training split and the body."""

    def __init__(self, bundle_dir: str, data_dir: str, batch: int = 16, n_frames: int = 0, threads: int = 0):
        self.bundle = load_bundle(bundle_dir)
        self.test = read_dataset(data_dir, "test")
        self.train = read_dataset(data_dir, "train")
        self.body = Body.load(os.path.join(data_dir, "body.npz"))
        if self.body.topology_hash != self.bundle.manifest["topology_hash"]:
            raise SystemExit(f"{data_dir}: its body's topology differs from the bundle's; evaluate on the bundle's own data")
        self.repeats, own = repeat_rows(self.test)
        self.n = own if not n_frames else min(n_frames, own)
        self.batch, self.threads = batch, threads
        self.pose = _pose126(self.test.rot[:self.n])
        self.outfit = np.asarray(self.test.clo_label[:self.n], np.float32)
        self.dec = Decoder(self.bundle, threads=threads, max_batch=batch)
        self.motion = motion_inputs(self.bundle, self.test, self.n)

    def mo(self, rows):
        """The motion windows of frames ``rows`` (None for a pose-only bundle)."""
        return None if self.motion is None else self.motion[rows]

    def encode(self, disp: np.ndarray) -> np.ndarray:
        """The posterior means of displacements (B, V, 3), through the bundle's encoder."""
        return encode(self.bundle, disp, threads=self.threads)[0]


def repeats_of(phase_meta: dict) -> dict[int, int]:
    """{sequence index: index of its repeat} of a phase's meta (``meta["phases"][phase]``)."""
    names, infos = phase_meta.get("sequences", []), phase_meta.get("info", [])
    return {names.index(i["repeat_of"]): j for j, i in enumerate(infos) if i.get("repeat_of") in names}


def repeat_rows(test) -> tuple[dict, int]:
    """The test split's repeats (a sequence simulated again with its cloth 0.1 % heavier,
    docs/training-data.md): ({sequence id: rows of its repeat}, the number of rows before them).
    Every measure but the noise floor reads only those first rows; the repeats come last, each
    with its sequence's frames and motion (else SystemExit)."""
    seqs = np.asarray(test.seq)
    rep = repeats_of(test.meta.get("phases", {}).get("test", {}))
    if not rep:
        return {}, len(seqs)
    first = int(np.flatnonzero(np.isin(seqs, list(rep.values())))[0])
    if not np.isin(seqs[first:], list(rep.values())).all():
        raise SystemExit("the test split's repeats are not its last sequences: pack it again with make simdata")
    out = {}
    for b, j in rep.items():
        rows, own = np.flatnonzero(seqs == j), np.flatnonzero(seqs == b)
        if len(rows) != len(own) or not np.allclose(test.rot[rows], test.rot[own], atol=1e-5):
            raise SystemExit(f"the test split's repeat {j} does not play the motion of its sequence {b}: simulate it again")
        out[b] = rows
    return out, first


def covered_vertices(disp, n: int) -> np.ndarray:
    """(V,) bool: the vertices some of the first ``n`` frames of ``disp`` (N, V, 3) displace."""
    out = np.zeros(disp.shape[1], bool)
    for s in range(0, n, 256):
        out |= np.abs(np.asarray(disp[s:min(n, s + 256)])).max(axis=(0, 2)) > 1e-4
    return out


def load_coma(coma_ckpt: str | None, body):
    """The CoMA-style baseline of ``coma_ckpt`` on the body's mesh hierarchy; None without one."""
    if not (coma_ckpt and os.path.isfile(coma_ckpt)):
        return None
    from .checkpoint import load_checkpoint
    from .mesh import HIERARCHY_CACHE, cached_hierarchy

    hier = cached_hierarchy(body.vertices, body.faces, HIERARCHY_CACHE)
    return load_checkpoint(coma_ckpt, hier)[0]


def autoencoding(t: TestSplit, ladder: "PCALadder", coma, edges, garment: np.ndarray, log=print) -> tuple[dict, dict, dict]:
    """Every test frame encoded and decoded with its own pose and outfit (and motion window; for a
    motion bundle also at Dynamics 0), by PCA at every rung of ``ladder`` (its rung at the model's
    latent size is the "pca" row) and the CoMA-style baseline. Returns the per-vertex
    errors (m) {method: [(B, V)]}, the folds {"simulator", "reconstruction": [per batch]} and the
    counts {"folded_over", "past_middle": {"simulator", "reconstruction": [(count, counted) per
    batch]}} (:func:`_folded_count`, :func:`_past_middle`)."""
    err = {"cape": [], "pca": [], "coma": [], "dynamics_zero": []}
    folds = {"simulator": [], "reconstruction": []}
    over = {key: {"simulator": [], "reconstruction": []} for key in ("folded_over", "past_middle")}
    for s in range(0, t.n, t.batch):
        e = min(t.n, s + t.batch)
        gt = np.array(t.test.disp[s:e], np.float32)  # a copy: torch warns on the read-only memmap
        mu = t.encode(gt)
        rec = t.dec.decode(mu, t.pose[s:e], t.outfit[s:e], motion=t.mo(slice(s, e)))
        err["cape"].append(np.linalg.norm(rec - gt, axis=-1))
        if t.motion is not None:
            rec0 = t.dec.decode(mu, t.pose[s:e], t.outfit[s:e], motion=t.mo(slice(s, e)), dynamics=0.0)
            err["dynamics_zero"].append(np.linalg.norm(rec0 - gt, axis=-1))
        folds["simulator"].append(fold_measure(gt, edges, garment))
        folds["reconstruction"].append(fold_measure(rec, edges, garment))
        rot = _rotmats(t.test.rot[s:e])
        over["folded_over"]["simulator"].append(_folded_count(t.body, gt, rot))
        over["folded_over"]["reconstruction"].append(_folded_count(t.body, rec, rot))
        sel = np.flatnonzero(np.arange(s, e) % MEDIAL_EVERY == 0)
        if len(sel):
            over["past_middle"]["simulator"].append(_past_middle(t.body, gt[sel], rot[sel]))
            over["past_middle"]["reconstruction"].append(_past_middle(t.body, rec[sel], rot[sel]))
        err["pca"].append(ladder.add(gt)[ladder.ks.index(t.bundle.latent_size)])
        if coma is not None:
            import torch

            with torch.no_grad():
                r, _, _ = coma(torch.from_numpy(gt))
            err["coma"].append(np.linalg.norm(r.numpy() - gt, axis=-1))
        log(f"auto-encoding {e}/{t.n}")
    return err, folds, over


def _rotmats(rot: np.ndarray) -> np.ndarray:
    """(B, 216) packed rotations as (B, 24, 3, 3)."""
    return np.asarray(rot, np.float64).reshape(len(rot), 24, 3, 3)


def _folded_count(body: Body, disp: np.ndarray, rot: np.ndarray, moved_m: float = 1e-3) -> tuple[int, int]:
    """(faces folded over, faces counted) of displacements (B, V, 3) metres at rotations
    (B, 24, 3, 3): a face counts where all three of its vertices move more than ``moved_m``
    (the decoder's output is nowhere exactly zero inside its mask), and folds over where the
    posed clothed face points against the posed body face (:func:`capenet.data.simulated.folded_faces`)."""
    d = np.where((np.linalg.norm(disp, axis=-1) > moved_m)[..., None], disp, 0.0)
    flip, counted = folded_faces(body, d, rot)
    return int(flip.sum()), int(counted.sum())


#: make eval counts the offsets past the middle of a gap of the body on every MEDIAL_EVERY-th test
#: frame; one counts where :func:`capenet.data.simulated.clip_medial` cuts it by more than MEDIAL_CUT_M
MEDIAL_EVERY, MEDIAL_CUT_M = 8, 0.005


def _past_middle(body: Body, disp: np.ndarray, rot: np.ndarray) -> tuple[int, int]:
    """(offsets past the middle of the gap, offsets counted) of displacements (B, V, 3) metres at
    rotations (B, 24, 3, 3): an offset over MEDIAL_MIN counts, and is past the middle where its
    cloth point lies nearer another part of the posed body than 0.7 times the offset, by more
    than MEDIAL_CUT_M (the armpit fin: the data's rays that met the sleeve beyond the arm)."""
    out, stats = clip_medial(body, disp, rot)
    cut = np.linalg.norm(disp, axis=-1) - np.linalg.norm(out, axis=-1) > MEDIAL_CUT_M
    return int(cut.sum()), int(stats["checked"])


def _fraction(counts: list) -> float:
    """The share counted of (count, counted) pairs (:func:`_folded_count`, :func:`_past_middle`)."""
    c = np.asarray(counts, np.int64).reshape(-1, 2).sum(0)
    return float(c[0] / max(c[1], 1))


def error_summary(err: dict, clothing: np.ndarray, covered: np.ndarray) -> dict:
    """Where the error sits, per method: all vertices (mean, sd, median), the clothing vertices
    (the headline), the vertices some test garment covers and bare skin (zero displacement)."""
    out = {}
    for k, v in err.items():
        if v:
            e = np.concatenate(v) * 1000
            part = lambda m: float(e[:, m].mean()) if m.any() else None  # noqa: E731
            out[k] = dict(_stats(e), ae_clothing_mm=part(clothing), ae_covered_mm=part(covered), ae_bare_mm=part(~covered))
    return out


def posedep_sequence(t: TestSplit, rows: np.ndarray, repeat: np.ndarray | None = None) -> tuple[np.ndarray, dict, dict]:
    """One test sequence (frames ``rows``): its middle frame encoded, every frame decoded from
    that code with its own pose (and motion), against reusing that frame's displacements
    (rigid); *anchored*: the encoded frame's true garment plus CAPE's pose-dependent change.
    With the rows of the sequence's ``repeat`` (the same motion and garment simulated again)
    also the simulator as a predictor of itself: the repeat's frames (``simulator_repeat``) and,
    anchored like CAPE's, the encoded frame plus the repeat's change from it.
    Returns each frame's distance from the encoded one, {prediction: (per-frame error over all
    vertices, over the garment's)} (m) and, where frames revisit a pose of the sequence, their
    garment errors for CAPE (and Dynamics 0, and the repeat)."""
    k0 = rows[len(rows) // 2]
    g0 = np.asarray(t.test.disp[k0:k0 + 1], np.float32)
    mu = t.encode(g0)
    rec = t.dec.decode(mu, t.pose[rows], t.outfit[rows], motion=t.mo(rows))
    gt = np.asarray(t.test.disp[rows[0]:rows[-1] + 1], np.float32)
    anchored = g0 + (rec - rec[rows == k0])
    cloth = np.abs(gt).max(axis=(0, 2)) > 1e-4
    preds = [("cape", rec), ("cape_anchored", anchored), ("rigid", np.broadcast_to(g0, gt.shape))]
    if t.motion is not None:
        preds.append(("dynamics_zero", t.dec.decode(mu, t.pose[rows], t.outfit[rows], motion=t.mo(rows), dynamics=0.0)))
    if repeat is not None:  # its frames and motion are its sequence's (checked by repeat_rows)
        rep = np.asarray(t.test.disp[repeat[0]:repeat[-1] + 1], np.float32)
        preds += [("simulator_repeat", rep), ("simulator_repeat_anchored", g0 + (rep - rep[rows == k0]))]
    # the frames that revisit a pose of their sequence (quasi_static's pairs): what a pose-only
    # model must get wrong on one of the two, and motion can tell apart
    same = same_pose_frames(t.pose[rows])
    same_err = {key: np.linalg.norm(pred[same] - gt[same], axis=-1)[:, cloth].mean(1)
                for key, pred in preds if key in ("cape", "dynamics_zero", "simulator_repeat")} if same.any() else {}
    errs = {}
    for key, pred in preds:
        e = np.linalg.norm(pred - gt, axis=-1)
        errs[key] = (e.mean(1), e[:, cloth].mean(1))
    return np.abs(rows - k0), errs, same_err


def pose_dependence(t: TestSplit, report: dict) -> None:
    """Pose dependence (supplementary S3.2) over the test sequences of three frames or more
    (:func:`posedep_sequence`), into ``report``: CAPE's, anchored and rigid errors, the
    same-pose frames', the Dynamics 0 ones and the garment error by distance from the encoded frame."""
    seqs = np.asarray(t.test.seq[:t.n])
    keys = ("cape", "cape_anchored", "rigid") + (("dynamics_zero",) if t.motion is not None else ())
    pd, pd_cloth = {k: [] for k in keys}, {k: [] for k in keys}
    offsets = []  # frames between each decoded frame and its sequence's encoded frame
    same_pose: dict[str, list] = {}
    noise_off, noise_err, noise_same = [], {}, []  # the sequences with a repeat
    for sid in np.unique(seqs):
        rows = np.flatnonzero(seqs == sid)
        if len(rows) < 3:
            continue
        off, errs, same_err = posedep_sequence(t, rows, t.repeats.get(int(sid)))
        offsets.append(off)
        if "simulator_repeat" in errs:
            noise_off.append(off)
            for key, (_, e_cloth) in errs.items():
                noise_err.setdefault(key, []).append(e_cloth)
            noise_same.append(same_err)
        for key, (e_all, e_cloth) in errs.items():
            if key in pd:
                pd[key].append(e_all)
                pd_cloth[key].append(e_cloth)
        for key, e in same_err.items():
            if key != "simulator_repeat":
                same_pose.setdefault(key, []).append(e)
    mm = lambda v: float(np.concatenate(v).mean() * 1000)  # noqa: E731
    if noise_off:
        report["noise_floor"] = noise_floor(noise_off, noise_err, noise_same, len(offsets))
    report["cape"].update(posedep_mean_mm=mm(pd["cape"]), posedep_garment_mm=mm(pd_cloth["cape"]),
                          posedep_anchored_mean_mm=mm(pd["cape_anchored"]), posedep_anchored_garment_mm=mm(pd_cloth["cape_anchored"]))
    report["rigid"] = {"posedep_mean_mm": mm(pd["rigid"]), "posedep_garment_mm": mm(pd_cloth["rigid"])}
    if same_pose:
        report["same_pose_pairs"] = {"frames": int(sum(len(v) for v in same_pose["cape"])),
                                     **{f"{k}_garment_mm": mm(v) for k, v in same_pose.items()},
                                     "rule": f"frames at least {SAME_POSE_GAP} apart in a sequence whose pose features differ "
                                             f"by less than {SAME_POSE_TOL} (docs/training-data.md)"}
    if "dynamics_zero" in pd:
        report["dynamics_zero"].update(posedep_mean_mm=mm(pd["dynamics_zero"]), posedep_garment_mm=mm(pd_cloth["dynamics_zero"]))
    report["posedep_sequences"] = len(pd["cape"])
    off = np.concatenate(offsets) if offsets else np.zeros(0, int)
    by = {"offset_frames": sorted(int(o) for o in np.unique(off) if (off == o).sum() >= len(offsets))}  # offsets the sequences reach
    for key, v in pd_cloth.items():
        e = np.concatenate(v) * 1000 if v else np.zeros(0)
        by[key] = [float(e[off == o].mean()) for o in by["offset_frames"]]
    report["posedep_garment_by_offset_mm"] = by


def noise_floor(offsets: list, errs: dict, same_pose: list, n_sequences: int) -> dict:
    """The simulator against itself (:func:`posedep_sequence` with a repeat), over the test
    sequences that have a repeat (per sequence: its frames' distances from the encoded frame
    ``offsets``, {prediction: garment errors (m)} ``errs`` and the same-pose errors): mean garment
    errors (mm) of CAPE, rigid and the repeat, plain and anchored, overall and by distance from
    the encoded frame, and on the frames that revisit a pose. What the repeat misses of its
    sequence is the solver's own path (contact, fold choice): no prediction from the motion can be
    expected to come closer to one simulation than another simulation of the same motion does
    (the mean of many would, by about 1/√2 in rms)."""
    off = np.concatenate(offsets)
    at = sorted(int(o) for o in np.unique(off) if (off == o).sum() >= len(offsets))
    out = {"sequences": len(offsets), "of_sequences": n_sequences, "mass_change": REPEAT_MASS,
           "garment_mm": {k: float(np.concatenate(v).mean() * 1000) for k, v in errs.items()},
           "by_offset_mm": {"offset_frames": at, **{k: [float(np.concatenate(v)[off == o].mean() * 1000) for o in at]
                                                    for k, v in errs.items()}}}
    same = [s for s in same_pose if s]
    if same:
        out["same_pose_garment_mm"] = {k: float(np.concatenate([s[k] for s in same]).mean() * 1000) for k in same[0]}
        out["same_pose_frames"] = int(sum(len(s["cape"]) for s in same))
    return out


def speed_pair_frames(t: TestSplit) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """The test split's speed replays (a sequence's motion and garment played at another speed,
    docs/training-data.md) against their sequences: per replay whose sequence is in the split,
    (speed, replay rows, sequence rows) of the motion frames that show the same pose (replay
    motion frame i against the sequence's frame i·speed where that is a whole frame)."""
    ph = t.test.meta.get("phases", {}).get("test", {})
    names, infos = ph.get("sequences", []), ph.get("info", [])
    m = t.test.meta
    m0 = m.get("settle_frames", 0) + m.get("transition_frames", 0) - m.get("recorded_from_frame", 0)
    seqs = np.asarray(t.test.seq[:t.n])
    out = []
    for j, info in enumerate(infos):
        if not info.get("replay_of") or info["replay_of"] not in names:
            continue
        rr, rb = np.flatnonzero(seqs == j), np.flatnonzero(seqs == names.index(info["replay_of"]))
        u = np.arange(max(len(rr) - m0, 0)) * float(info["speed"])
        keep = (np.abs(u - np.round(u)) < 1e-6) & (m0 + np.round(u) < len(rb))
        if keep.any():
            out.append((float(info["speed"]), rr[m0 + np.flatnonzero(keep)], rb[m0 + np.round(u[keep]).astype(int)]))
    return out


#: low-pass time constants (s) of :func:`vertex_kinematics` (0: the finite difference as it is)
KIN_TAUS = (0.0, 0.1, 0.3)


def vertex_kinematics(body: Body, rot: np.ndarray, trans: np.ndarray, fps: float, vertices: np.ndarray,
                      taus: tuple = KIN_TAUS) -> np.ndarray:
    """What a motion model could know of how each vertex moves: (T, n, 6·len(taus)) float32, per
    frame of a sequence and vertex of ``vertices`` (n indices), the vertex's velocity (m/s) and
    acceleration (m/s²) on the bare posed body (``rot`` (T, 24, 3, 3) local rotations, ``trans``
    (T, 3) root translation, metres), from the frame and the ones before it (the first pose held
    before the first frame, as the motion window does), in the vertex's own skinning frame (the
    frame its displacements are in), low-passed causally at each time constant of ``taus`` (s)."""
    from cape_addon.core.body import blend_transforms, forward_kinematics

    from .data.motions import lowpass

    T = len(rot)
    G = forward_kinematics(body.joints, body.parents, np.asarray(rot, np.float64).reshape(T, 24, 3, 3))
    A = blend_transforms(body.weights[vertices], G)  # (T, n, 3, 4)
    p = np.einsum("tvik,vk->tvi", A[..., :3], body.vertices[vertices]) + A[..., 3] + np.asarray(trans)[:, None]
    p = np.concatenate([p[:1], p[:1], p])  # the first pose held before the first frame
    vel, acc = (p[2:] - p[1:-1]) * fps, (p[2:] - 2 * p[1:-1] + p[:-2]) * fps ** 2  # both 0 at the first frame
    out = []
    for x in (vel, acc):
        x = np.einsum("tvji,tvj->tvi", A[..., :3], x)  # Aᵀ x: into the vertex's frame
        out += [x if tau <= 0 else lowpass(x, tau, fps) for tau in taus]
    return np.concatenate(out, axis=-1).astype(np.float32)


#: ridges :func:`kinematic_r2` tries: how strongly each vertex's map is pulled towards its body
#: part's, and that towards zero (relative to one vertex's mean diagonal of the normal
#: equations; inf: no map)
KIN_RIDGES = (1e-2, 1e-1, 1.0, 10.0, 100.0, np.inf)


def kinematic_r2(folds: list, groups: np.ndarray, ridges: tuple = KIN_RIDGES) -> tuple[float, float]:
    """How much of per-vertex targets a per-vertex linear map of the vertex's kinematics explains
    on data it was not fitted to. ``folds`` is a list of (X (P, n, F), Y (P, n, 3)) of the same n
    vertices (rows of a vertex a pair does not cover: zero in both); ``groups`` (n,) the body part
    of each vertex. Each fold is predicted by the maps fitted on the others: per body part one
    ridge least-squares map of all its vertices (pulled towards zero as strongly as one vertex's
    map), and per vertex its own, pulled towards the part's by the ridge. The share of the
    targets' sum of squares removed, 1 − Σ‖Y − XW‖² / Σ‖Y‖², is taken at the best of
    ``ridges``. Returns (share, ridge): 0 at ridge inf (no map) where the kinematics predict
    nothing that holds beyond the frames they were fitted on."""
    groups = np.asarray(groups)
    XtX = [np.einsum("pvi,pvj->vij", X, X, dtype=np.float64) for X, _ in folds]
    XtY = [np.einsum("pvi,pvj->vij", X, Y, dtype=np.float64) for X, Y in folds]
    tot = sum(float((np.asarray(Y, np.float64) ** 2).sum()) for _, Y in folds)
    if tot <= 0:
        return 0.0, float(ridges[0])
    F = XtX[0].shape[1]
    best = (-np.inf, float(ridges[0]))
    for ridge in ridges:
        res = 0.0
        for k, (X, Y) in enumerate(folds):
            a = sum(m for i, m in enumerate(XtX) if i != k)
            b = sum(m for i, m in enumerate(XtY) if i != k)
            if np.isinf(ridge):  # no map at all
                res += float((np.asarray(Y, np.float64) ** 2).sum())
                continue
            Wg = np.zeros((groups.max() + 1, F, 3))
            for g in np.unique(groups):  # the part's map: the same ridge as one of its vertices'
                m = groups == g
                ag, bg = a[m].sum(0), b[m].sum(0)
                Wg[g] = np.linalg.solve(ag + (ridge * np.trace(ag) / (F * m.sum()) + 1e-12) * np.eye(F), bg)
            lam = ridge * np.trace(a, axis1=1, axis2=2)[:, None, None] / F + 1e-12
            W = np.linalg.solve(a + lam * np.eye(F), b + lam * Wg[groups])  # (n, F, 3)
            res += float(((Y - np.einsum("pvi,vij->pvj", X, W)) ** 2).sum())
        best = max(best, (1.0 - res / tot, float(ridge)))
    return best


def speed_pairs(t: TestSplit, covered: np.ndarray) -> dict | None:
    """What the speed alone changes: over the frame pairs of :func:`speed_pair_frames` (the same
    pose at two speeds), the simulator's difference between the two frames against the model's
    (both decoded from the code of the sequence's middle frame, each with its own motion
    window): mean norms per garment vertex (mm) of the simulator's difference, the model's, and
    the error of the model's (at Dynamics 0 the model's difference is nothing: its error is the
    simulator's difference). ``kinematic_r2``: how much of the simulator's difference is a
    function of what each vertex's own recent motion did, measured as the share per-vertex linear
    maps of the difference in :func:`vertex_kinematics` (pulled towards one map per body part)
    explain, fitted on the first half of every replay's pairs and scored on the second, and the
    reverse (:func:`kinematic_r2`; about 0: the kinematics predict nothing of it beyond the
    frames they were fitted on), over the ``covered`` (V,) vertices (some test garment covers them).
    None without replays or a motion input."""
    pairs = speed_pair_frames(t)
    if not pairs or t.motion is None:
        return None
    rows: dict[str, list] = {"simulator": [], "cape": [], "cape_error": [], "dynamics_zero_error": []}
    by_speed: dict[float, list] = {}
    seqs, fps = np.asarray(t.test.seq[:t.n]), float(t.test.meta.get("fps", 30.0))
    verts = np.flatnonzero(covered)

    def kin(r):
        s = np.flatnonzero(seqs == seqs[r[0]])
        return vertex_kinematics(t.body, t.test.rot[s], t.test.trans[s], fps, verts)[r - s[0]]

    halves = [([], []), ([], [])]
    for speed, rr, rb in pairs:
        gr, gb = (np.asarray(t.test.disp[r], np.float32) for r in (rr, rb))
        mid = rb[len(rb) // 2]
        mu = np.repeat(t.encode(np.asarray(t.test.disp[mid:mid + 1], np.float32)), len(rr), 0)
        dr = t.dec.decode(mu, t.pose[rr], t.outfit[rr], motion=t.mo(rr))
        db = t.dec.decode(mu, t.pose[rb], t.outfit[rb], motion=t.mo(rb))
        zr = t.dec.decode(mu, t.pose[rr], t.outfit[rr], motion=t.mo(rr), dynamics=0.0)
        zb = t.dec.decode(mu, t.pose[rb], t.outfit[rb], motion=t.mo(rb), dynamics=0.0)
        cloth = (np.abs(gr).max(axis=(0, 2)) > 1e-4) | (np.abs(gb).max(axis=(0, 2)) > 1e-4)
        norm = lambda x: np.linalg.norm(x, axis=-1)[:, cloth].mean(1) * 1000  # noqa: E731
        sim, model = gr - gb, dr - db
        got = {"simulator": norm(sim), "cape": norm(model), "cape_error": norm(sim - model),
               "dynamics_zero_error": norm(sim - (zr - zb))}
        for k, v in got.items():
            rows[k].append(v)
        by_speed.setdefault(speed, []).append(got)
        on = cloth[verts][None, :, None]
        x, y = (kin(rr) - kin(rb)) * on, sim[:, verts] * on
        h = len(rr) // 2
        for i, part in enumerate((slice(0, h), slice(h, None))):
            halves[i][0].append(x[part])
            halves[i][1].append(y[part])
    out = {f"{k}_mm": float(np.concatenate(v).mean()) for k, v in rows.items()}
    out["explained"] = 1.0 - out["cape_error_mm"] / out["dynamics_zero_error_mm"]
    r2, ridge = kinematic_r2([(np.concatenate(X), np.concatenate(Y)) for X, Y in halves], t.body.weights[verts].argmax(1))
    out["kinematic_r2"], out["kinematic_ridge"] = r2, None if np.isinf(ridge) else ridge  # None: no map was best
    out["kinematic_taus_s"] = list(KIN_TAUS)
    out.update(pairs=int(sum(len(rr) for _, rr, _ in pairs)), replays=len(pairs),
               by_speed={f"{s:g}": {k: float(np.concatenate([g[k] for g in v]).mean()) for k in rows}
                         for s, v in sorted(by_speed.items())})
    return out


def sample_validity(t: TestSplit, picks, edges, normals: np.ndarray, garment: np.ndarray, n_samples: int) -> tuple[dict, list, dict]:
    """``n_samples`` samples of random z at each test frame of ``picks``: the fraction of garment
    vertices more than 1 mm inside the body and the spread across samples (the report's
    ``samples``), their folds (one per frame) and, per frame, the (count, counted) pairs of their
    faces folded over and their offsets past the middle of a gap {"folded_over", "past_middle": [...]}
    (:func:`_folded_count`, :func:`_past_middle`)."""
    inside, spread, folds = [], [], []
    over = {"folded_over": [], "past_middle": []}
    for k in picks:
        Z = np.stack([sample_z(1000 + j, t.bundle.latent_size) for j in range(n_samples)])
        S = t.dec.decode(Z, np.repeat(t.pose[k:k + 1], n_samples, 0), np.repeat(t.outfit[k:k + 1], n_samples, 0),
                         motion=None if t.motion is None else np.repeat(t.motion[k:k + 1], n_samples, 0))
        folds.append(fold_measure(S, edges, garment))
        R = np.repeat(_rotmats(t.test.rot[k:k + 1]), n_samples, 0)
        over["folded_over"].append(_folded_count(t.body, S, R))
        over["past_middle"].append(_past_middle(t.body, S, R))
        dn = np.einsum("svk,vk->sv", S, normals)
        inside.append((dn[:, garment] < -1e-3).mean())
        spread.append(S.std(0).mean() * 1000)
    return ({"inside_fraction": float(np.mean(inside)), "spread_mm": float(np.mean(spread)), "n_samples": n_samples,
             "inside_threshold_mm": 1.0}, folds, over)


def label_adherence(t: TestSplit, clothing: np.ndarray, normals: np.ndarray) -> tuple[dict, dict]:
    """The outfit label against the code: z ~ N(0, I) (:data:`ADHERENCE_SEEDS` seeds, each with
    every outfit, on test poses), and the test split's ground truth, by :func:`follows_label`.
    Returns the report's ``label_adherence`` and the raw samples' inside fraction (clothing
    vertices more than 1 mm inside, before Keep Outside) for its ``samples``."""
    names = list(t.bundle.outfits)
    regions = adherence_regions(t.train, names)
    seeds = ADHERENCE_SEEDS
    Z = np.stack([sample_z(2000 + j, t.bundle.latent_size) for j in range(seeds)])
    frames = np.linspace(0, t.n - 1, seeds).astype(int)
    ok, oidx, raw_inside = [], [], []
    for k in range(len(names)):
        oh = np.zeros((seeds, len(names)), np.float32)
        oh[:, k] = 1
        S = t.dec.decode(Z, t.pose[frames], oh, motion=None if t.motion is None else t.motion[frames])
        ok.append(follows_label(S, np.full(seeds, k), regions, names))
        oidx.append(np.full(seeds, k))
        dn = np.einsum("svk,vk->sv", S, normals)
        raw_inside.append((dn[:, clothing] < -1e-3).mean(1))
    gt_idx = np.asarray(t.test.clo_label[:t.n]).argmax(1)
    gt_ok = np.concatenate([follows_label(np.asarray(t.test.disp[s:min(t.n, s + 256)]), gt_idx[s:s + 256], regions, names)
                            for s in range(0, t.n, 256)])
    return ({"model": _adherence_summary(np.concatenate(ok), np.concatenate(oidx), names),
             "ground_truth": _adherence_summary(gt_ok, gt_idx, names), "outfits": names,
             "seeds": seeds, "clothed_threshold_mm": CLOTHED_MM, "region_vertices": {k: int(v.sum()) for k, v in regions.items()}},
            {"inside_raw_fraction": float(np.mean(np.concatenate(raw_inside))), "inside_raw_samples": int(seeds * len(names))})


def evaluate(bundle_dir: str, data_dir: str, coma_ckpt: str | None = None, batch: int = 16, n_frames: int = 0,
             n_samples: int = 24, threads: int = 0, log=print) -> dict:
    """``make eval``'s measurements of a bundle on the test split of ``data_dir`` (the first
    ``n_frames`` frames where given): the report (``eval/report.json``) that
    :mod:`capenet.evaluate_report` writes the page from."""
    t0 = time.time()
    t = TestSplit(bundle_dir, data_dir, batch, n_frames, threads)
    N = t.n
    from .losses import mesh_edges

    edges = mesh_edges(t.body.faces)
    covered = covered_vertices(t.test.disp, N)  # vertices some test garment covers
    nz = t.bundle.latent_size
    ladder = PCALadder(PCA(t.train.disp, max(nz, *PCA_LADDER)), sorted({nz, *PCA_LADDER}))
    err, folds, over = autoencoding(t, ladder, load_coma(coma_ckpt, t.body), edges, covered, log)
    report = {"bundle": t.bundle.name, "data": os.path.relpath(os.path.abspath(data_dir), ROOT), "test_frames": int(N),
              "splits": splits_of(data_dir)}
    clothing, report["clothing_source"] = clothing_vertices(t.train, t.test, data_dir=data_dir)
    report.update(error_summary(err, clothing, covered))
    report["pca_by_latent"] = ladder.report(clothing)
    report["clothing_vertices"] = int(clothing.sum())
    report["covered_vertices"] = int(covered.sum())
    pose_dependence(t, report)
    sp = speed_pairs(t, covered)
    if sp:
        report["speed_pairs"] = sp
    # samples: validity and diversity, at 8 test frames
    normals = vertex_normals(t.body.vertices, t.body.faces)
    garment = covered_vertices(t.test.disp, min(N, 200))
    picks = np.random.default_rng(0).choice(N, min(8, N), replace=False)
    report["samples"], folds["samples"], sampled = sample_validity(t, picks, edges, normals, garment, n_samples)
    report["label_adherence"], raw = label_adherence(t, clothing, normals)
    report["samples"].update(raw)
    report["folds"] = {k: float(np.mean(v)) for k, v in folds.items()}
    report["folds"]["measure"] = "mean norm of the uniform mesh Laplacian of the displacements, garment vertices (mm)"
    for key, counts in sampled.items():
        over[key]["samples"] = counts
        report[key] = {k: _fraction(v) for k, v in over[key].items()}
    report["folded_over"]["measure"] = ("share of the clothed faces (all three vertices moved > 1 mm) whose posed "
                                        "clothed face points against the posed body face under it")
    report["past_middle"]["measure"] = (f"share of the offsets over {MEDIAL_MIN * 100:g} cm (every {MEDIAL_EVERY}th test "
                                        f"frame; the samples' frames) whose cloth point lies nearer another part of "
                                        f"the posed body than 0.7 times the offset, by more than "
                                        f"{MEDIAL_CUT_M * 1e3:g} mm (clip_medial)")
    report["style"] = style_spread(t.dec, t.bundle, t.train, t.test, t.pose, t.outfit, picks, garment, n_samples, t.motion)
    report["checks"] = checks(report)
    report["seconds"] = round(time.time() - t0, 1)
    return report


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
        rep = list(repeats_of(info).values())
        if rep and seq is not None:  # the repeats (make eval's noise floor) apart from the phase's own sequences
            n_rep = int(np.isin(seq, rep).sum())
            out[ph].update(frames=int(frames) - n_rep, sequences=out[ph]["sequences"] - len(rep),
                           repeats={"sequences": len(rep), "frames": n_rep})
    return out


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


def write_report(report: dict, path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(report, fh, indent=2, sort_keys=True)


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
    end = "\r" if sys.stdout.isatty() else "\n"  # progress on one terminal line; a line per step in a log file
    rep = evaluate(a.bundle, a.data, a.coma, n_frames=a.frames, log=lambda s: print(s, end=end, flush=True))
    rep["latent_size"] = load_bundle(a.bundle).latent_size
    path = os.path.join(a.out, "report.json")
    write_report(rep, path)
    if a.bundle_metrics:
        record_in_bundle(a.bundle, rep)
    if not a.no_pictures:  # the pictures of decoded meshes need the bundle and the data: drawn here
        from .evaluate_pictures import render_all

        rep["pictures"] = render_all(a.bundle, a.data, os.path.join(os.path.dirname(a.doc), "images"))
        write_report(rep, path)
    if a.doc:  # the page and posedep.png from the report alone: again with `python -m capenet.evaluate_report`
        from . import evaluate_report

        evaluate_report.main(["--report", path, "--doc", a.doc] + (["--no-pictures"] if a.no_pictures else []))
    print()
    print(json.dumps(rep, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
