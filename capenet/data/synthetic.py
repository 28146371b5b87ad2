"""Synthetic clothing data on the open body: procedural motions × procedural garments.

    python -m capenet.data.synthetic --out data/synthetic --seed 0 \\
        [--train-sequences 240 --test-sequences 40 --frames 54] [--swing 0]
    python -m capenet.data.synthetic --grid docs/images/synthetic_grid.png
    python -m capenet.data.synthetic --stats [--data data/synthetic]

A :class:`DataSource` yields :class:`capenet.data.layout.Sequence` objects; :func:`build_dataset`
packs them (``layout.write_dataset``) with the body asset as ``body.npz``. The defaults give
240 train × 50 frames = 12,000 frames and 40 test × 50 = 2,000 frames (54 generated per
sequence, the first and last 2 dropped as CAPE does), balanced over the four outfits.
Displacements are a function of the current frame's pose and the garment style only (the cloth
lag of :meth:`garments.GarmentInstance.sequence` is off unless ``--swing`` is given), since
that is all the network sees.

``--stats`` prints the two numbers the generator is designed for (:func:`stats`): how
pose-dependent the data are (the rigid baseline of the evaluation: per test sequence, the middle
frame's displacements reused on every frame; mean error per garment vertex) and how compact the
style space is (residual of an 18-component PCA of rest-pose displacements on held-out styles).

What any source must provide (a Blender cloth simulation on the same body can replace this
one): per sequence the SMPL pose (T, 72) (SMPL frame, root rotation free but ignored by the
network), ``rot = body.smpl_pose_to_rotmats(pose)`` (T, 24, 3, 3), displacements (T, V, 3)
metres in the body's REST pose and frame such that ``LBS(body.vertices + disp, rot)`` is the
clothed posed mesh (i.e. simulated cloth must be *unposed* with the body's skinning: the
inverse of each vertex's blended transform, applied to the cloth vertex associated with the
body vertex), the outfit index (order of ``layout.OUTFITS``), and an info dict; the body's
topology (``body.topology_hash``) must match, and train/test sequences must not share motions.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Iterator

import numpy as np

from cape_addon.core.body import Body, forward_kinematics, skin

from . import garments as G
from . import motions as M
from .layout import OUTFITS, Sequence, write_dataset

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_BODY = os.path.join(ROOT, "models", "bodies", "anny_default.npz")
GENERATOR_VERSION = f"synthetic-1/garments-{G.GARMENT_VERSION}"
FPS = 30
DROP = 2  # frames dropped at each end of a sequence, as CAPE does
# many short training clips (many garment styles) and full-length test sequences (the
# pose-dependence evaluation decodes whole sequences): 800 × (20 − 4) + 40 × (54 − 4) frames
DEFAULTS = {"train": 800, "test": 40, "frames": 20, "test_frames": 54}


class DataSource:
    """The interface every training-data source implements.

    ``sequences(split, n_sequences, frames)`` yields :class:`Sequence` objects with
    ``pose`` (T, 72) float SMPL axis-angle, ``rot`` (T, 24, 3, 3) local rotations in the body
    frame, ``disp`` (T, V, 3) rest-pose displacements (metres, body frame), ``outfit`` (index
    into :data:`OUTFITS`) and ``info`` (JSON-serialisable). It must be deterministic for a
    given construction (seed) and keep test motions disjoint from training ones.
    ``meta()`` returns the source's entries for ``meta.json``.
    """

    name = "abstract"
    body: Body

    def sequences(self, split: str, n_sequences: int, frames: int = DEFAULTS["frames"]) -> Iterator[Sequence]:
        raise NotImplementedError

    def meta(self) -> dict:
        return {"source": self.name}


class SyntheticSource(DataSource):
    """Procedural motions (:mod:`.motions`) dressed in procedural garments (:mod:`.garments`).

    Sequence ``k`` of a split uses motion ``k`` of :func:`motions.sample_motions`, outfit
    ``outfit_of(k)`` (every block of 4 sequences holds each outfit once, in a shuffled order)
    and a style drawn from ``SeedSequence([seed, split, k, 1])``; all deterministic by seed.
    """

    name = "synthetic"

    def __init__(self, body: Body, seed: int = 0, clearance: float = G.CLEARANCE, swing: float = 0.0):
        self.body = body
        self.seed = int(seed)
        self.swing = float(swing)  # cloth lag behind bone velocity (s); 0: a function of the pose only
        self.model = G.GarmentModel(body, clearance)

    def outfit_of(self, split: str, k: int) -> int:
        perm = np.random.default_rng([self.seed, M.SPLIT_ID[split], 20_000 + k // 4]).permutation(4)
        return int(perm[k % 4])

    def garment(self, split: str, k: int) -> G.GarmentInstance:
        rng = np.random.default_rng([self.seed, M.SPLIT_ID[split], k, 1])
        style = self.model.sample_style(rng, self.outfit_of(split, k))
        style.swing = self.swing
        return self.model.instance(style)

    def sequences(self, split: str, n_sequences: int, frames: int = DEFAULTS["frames"]) -> Iterator[Sequence]:
        for k, m in enumerate(M.sample_motions(split, self.seed, n_sequences, frames)):
            inst = self.garment(split, k)
            rot = self.body.smpl_pose_to_rotmats(m.poses)
            disp = inst.sequence(rot, FPS)
            outfit = inst.style.outfit
            yield Sequence(
                name=f"{m.name}_{OUTFITS[outfit]}",
                pose=m.poses.astype(np.float32), rot=rot.astype(np.float32), disp=disp.astype(np.float32),
                outfit=outfit,
                info={"motion": m.generator, "motion_params": m.params, "style": inst.style.to_dict(),
                      "split": split, "index": k},
            )

    def meta(self) -> dict:
        return {"source": self.name, "seed": self.seed, "generator_version": GENERATOR_VERSION,
                "dynamics": self.swing > 0, "swing_s": self.swing, "clearance_m": self.model.clearance,
                "style_dims": list(G.STYLE_DIMS),
                "split_rule": ("test motions: other random streams, every continuous motion parameter "
                               f"inside the held-out band {list(M.HELD_OUT)} of its range (train: outside), "
                               f"plus test-only generators {list(M.TEST_ONLY)}; test garment styles are "
                               "drawn from other random streams too")}


def trim(seq: Sequence, drop: int = DROP) -> Sequence:
    """Drop ``drop`` frames at both ends (CAPE drops the first and last 2 of each sequence)."""
    if drop <= 0:
        return seq
    sl = slice(drop, len(seq.pose) - drop)
    info = dict(seq.info, dropped_frames=drop)
    return Sequence(seq.name, seq.pose[sl], seq.rot[sl], seq.disp[sl], seq.outfit, info)


def build_dataset(out_dir: str, body_path: str = DEFAULT_BODY, seed: int = 0, n_train: int = DEFAULTS["train"],
                  n_test: int = DEFAULTS["test"], frames_per_seq: int = DEFAULTS["frames"], drop: int = DROP,
                  swing: float = 0.0, progress=print, test_frames_per_seq: int | None = None) -> dict:
    """Generate and write a packed synthetic dataset; returns the meta written.

    ``frames_per_seq`` (train) and ``test_frames_per_seq`` (test; default the same) frames are
    generated per sequence and ``drop`` dropped at each end, so a phase holds
    ``n × (frames − 2·drop)`` frames."""
    test_frames_per_seq = test_frames_per_seq or frames_per_seq
    for f in (frames_per_seq, test_frames_per_seq):
        if f - 2 * drop < 1:
            raise ValueError(f"{f} frames per sequence leave no frame after dropping {drop} at each end")
    t0 = time.time()
    body = Body.load(body_path)
    src = SyntheticSource(body, seed, swing=swing)
    phases = {}
    for split, n, frames in (("train", n_train, frames_per_seq), ("test", n_test, test_frames_per_seq)):
        seqs = []
        for i, s in enumerate(src.sequences(split, n, frames)):
            seqs.append(trim(s, drop))
            if progress and ((i + 1) % 20 == 0 or i + 1 == n):
                progress(f"  {split}: {i + 1}/{n} sequences ({time.time() - t0:.1f} s)")
        phases[split] = seqs
    os.makedirs(out_dir, exist_ok=True)
    shutil.copyfile(body_path, os.path.join(out_dir, "body.npz"))
    counts = {p: {"sequences": len(s), "frames": int(sum(len(q.pose) for q in s)),
                  "per_outfit": [int(sum(len(q.pose) for q in s if q.outfit == o)) for o in range(4)]}
              for p, s in phases.items()}
    meta = dict(src.meta(), vertex_count=body.n_vertices, topology_hash=body.topology_hash,
                outfits=list(OUTFITS), fps=FPS, body="body.npz", frames_per_sequence=frames_per_seq,
                test_frames_per_sequence=test_frames_per_seq,
                dropped_frames_per_end=drop, counts=counts)
    if progress:
        progress(f"  writing {out_dir} ...")
    meta = write_dataset(out_dir, phases, meta)
    if progress:
        size = sum(os.path.getsize(os.path.join(out_dir, f)) for f in os.listdir(out_dir))
        progress(f"done: {counts['train']['frames']} train / {counts['test']['frames']} test frames, "
                 f"{size / 1e9:.2f} GB, {time.time() - t0:.1f} s")
    return meta


# ================================================================================ statistics
def rigid_baseline_error(disp: np.ndarray, mid: int | None = None) -> dict:
    """The rigid baseline on one sequence (T, V, 3): the middle frame's displacements reused on
    every frame. Returns the mean per-vertex error (m) over garment vertices (any displacement
    in the sequence), the mean displacement magnitude there and the vertex count."""
    disp = np.asarray(disp, dtype=np.float32)
    mid = len(disp) // 2 if mid is None else mid
    mask = (disp != 0).any(axis=(0, 2))
    d = disp[:, mask].astype(np.float64)
    err = np.linalg.norm(d - d[mid][None], axis=-1)
    return {"rigid_m": float(err.mean()), "disp_m": float(np.linalg.norm(d, axis=-1).mean()),
            "rigid_p90_m": float(np.percentile(err, 90)), "vertices": int(mask.sum()),
            "rigid_all_vertices_m": float(err.sum(1).mean() / disp.shape[1])}


def pose_dependence(src: "SyntheticSource", n_sequences: int = DEFAULTS["test"], frames: int = DEFAULTS["test_frames"],
                    split: str = "test", drop: int = DROP) -> dict:
    """:func:`rigid_baseline_error` over the first ``n_sequences`` sequences of a split (trimmed
    as the dataset is); per outfit and overall (means over sequences)."""
    rows = []
    for s in src.sequences(split, n_sequences, frames):
        s = trim(s, drop)
        rows.append((s.outfit, rigid_baseline_error(s.disp)))
    return _summarise_rigid(rows)


def pose_dependence_packed(folder: str, phase: str = "test") -> dict:
    """:func:`rigid_baseline_error` on every sequence of a packed dataset's phase."""
    from .layout import read_dataset

    p = read_dataset(folder, phase)
    rows = []
    for k in np.unique(p.seq):
        sel = np.where(p.seq == k)[0]
        rows.append((int(p.clo_label[sel[0]].argmax()), rigid_baseline_error(np.asarray(p.disp[sel[0]:sel[-1] + 1]))))
    return _summarise_rigid(rows)


def _summarise_rigid(rows) -> dict:
    out = {"sequences": len(rows)}
    for key in ("rigid_m", "disp_m", "rigid_p90_m", "rigid_all_vertices_m"):
        out[key] = float(np.mean([r[key] for _, r in rows]))
    out["rigid_min_seq_m"] = float(min(r["rigid_m"] for _, r in rows))  # the least pose-dependent sequence
    out["per_outfit_rigid_m"] = {OUTFITS[o]: float(np.mean([r["rigid_m"] for oo, r in rows if oo == o]))
                                 for o in range(4) if any(oo == o for oo, _ in rows)}
    return out


def style_pca_residual(model: G.GarmentModel, n_fit: int = 100, n_test: int = 25, components: int = 18,
                       seed: int = 0) -> dict:
    """How compact the style space is: PCA with ``components`` components fitted on the rest-pose
    (identity rotations) displacements of ``n_fit`` styles per outfit, applied to ``n_test``
    other styles per outfit; mean / 90th-percentile per-vertex residual (m) on the held-out
    garment vertices (vertices with any displacement), and the mean displacement there."""
    g = model.geom
    R = np.tile(np.eye(3), (1, 24, 1, 1))

    def draw(stream, n):
        X, O = [], []
        for o in range(4):
            for i in range(n):
                st = model.sample_style(np.random.default_rng([seed, 7, stream, o, i]), o)
                X.append(model.instance(st).displacements(R, dtype=np.float64)[0, g.idx].reshape(-1))
                O.append(o)
        return np.stack(X), np.array(O)

    Xf, _ = draw(0, n_fit)
    Xt, Ot = draw(1, n_test)
    mu = Xf.mean(0)
    _, sv, Vt = np.linalg.svd(Xf - mu, full_matrices=False)
    B = Vt[:components]
    rec = mu + (Xt - mu) @ B.T @ B
    n = len(g.idx)
    res = np.linalg.norm((rec - Xt).reshape(len(Xt), n, 3), axis=-1)
    mag = np.linalg.norm(Xt.reshape(len(Xt), n, 3), axis=-1)
    gar = mag > 0
    per = {OUTFITS[o]: float(res[Ot == o][gar[Ot == o]].mean()) for o in range(4)}
    var = sv ** 2
    return {"residual_m": float(res[gar].mean()), "residual_p90_m": float(np.percentile(res[gar], 90)),
            "disp_m": float(mag[gar].mean()), "per_outfit_residual_m": per,
            "explained": float(var[:components].sum() / var.sum()), "components": components,
            "fit_styles": 4 * n_fit, "held_out_styles": 4 * n_test}


def stats(body_path: str = DEFAULT_BODY, seed: int = 0, n_sequences: int = DEFAULTS["test"],
          frames: int = DEFAULTS["test_frames"], data: str | None = None, pca: bool = True, out=print) -> dict:
    """Print and return the generator's two targets: pose dependence (rigid baseline on the test
    split, from ``data`` when given, else generated) and style compactness (18-component PCA)."""
    t0 = time.time()
    body = Body.load(body_path)
    src = SyntheticSource(body, seed)
    res = {}
    if data:
        res["pose"] = pose_dependence_packed(data)
        where = data
    else:
        res["pose"] = pose_dependence(src, n_sequences, frames)
        where = f"generated, seed {seed}"
    p = res["pose"]
    out(f"pose dependence ({where}, test split, {p['sequences']} sequences): rigid baseline "
        f"{p['rigid_m'] * 1e3:.2f} mm mean per garment vertex (p90 {p['rigid_p90_m'] * 1e3:.2f} mm, "
        f"least pose-dependent sequence {p['rigid_min_seq_m'] * 1e3:.2f} mm; over all vertices "
        f"{p['rigid_all_vertices_m'] * 1e3:.2f} mm), displacements {p['disp_m'] * 1e3:.2f} mm mean")
    out("  per outfit: " + ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in p["per_outfit_rigid_m"].items()))
    if pca:
        q = res["pca"] = style_pca_residual(src.model, seed=seed)
        out(f"style compactness ({q['components']}-component PCA of {q['fit_styles']} rest-pose styles, "
            f"{q['held_out_styles']} held out): residual "
            f"{q['residual_m'] * 1e3:.2f} mm mean (p90 {q['residual_p90_m'] * 1e3:.2f} mm) per garment vertex, "
            f"displacements {q['disp_m'] * 1e3:.2f} mm, explained variance {q['explained']:.4f}")
        out("  per outfit: " + ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in q["per_outfit_residual_m"].items()))
    out(f"({time.time() - t0:.1f} s)")
    return res


# ================================================================================ grid picture
PALETTE_TOP = [(0.22, 0.38, 0.62), (0.70, 0.22, 0.20), (0.25, 0.52, 0.35), (0.85, 0.85, 0.82), (0.55, 0.35, 0.60),
               (0.90, 0.65, 0.20)]
PALETTE_BOTTOM = [(0.30, 0.30, 0.33), (0.20, 0.25, 0.45), (0.45, 0.30, 0.22), (0.15, 0.15, 0.17), (0.35, 0.45, 0.35)]
SKIN = (0.86, 0.72, 0.62)

GRID_POSES = (("walk", 14), ("arm_raise_overhead", 18), ("squat", 20), ("reach", 22), ("torso_bend", 25),
              ("kick", 16), ("sit", 24))


def grid_cells(seed: int = 0, columns=GRID_POSES):
    """The grid: rows = outfits, columns = (motion generator, frame); a new style per cell."""
    return [(o, gen, frame, [seed, o, c]) for o in range(4) for c, (gen, frame) in enumerate(columns)]


def grid_meshes(body: Body, cells):
    """Posed clothed meshes for ``cells`` [(outfit, generator, frame, seed list)]. Returns
    (meshes [(V, F)], face_labels [(F,) 0 skin / 1 top / 2 bottom], colours [(3, 3)], labels)."""
    src = SyntheticSource(body, 0)
    meshes, flabels, colours, labels = [], [], [], []
    for k, (o, gen, frame, cseed) in enumerate(cells):
        rng = np.random.default_rng([99, *cseed])
        m = M.make_motion(gen, rng, "train", 54)
        style = src.model.sample_style(np.random.default_rng([98, *cseed]), o)
        inst = src.model.instance(style)
        rot = body.smpl_pose_to_rotmats(m.poses)
        disp = inst.sequence(rot, FPS)[frame]
        _, cu, cl = inst.displacements(rot[frame:frame + 1], return_coverage=True)
        T = forward_kinematics(body.joints, body.parents, rot[frame:frame + 1])
        Vp = skin(body.vertices[None] + disp[None].astype(np.float64), body.weights, T)[0]
        fu = (cu[0][body.faces] >= 0.5).all(1)
        fl = (cl[0][body.faces] >= 0.5).all(1)
        lab = np.where(fu, 1, np.where(fl, 2, 0)).astype(np.int32)
        meshes.append((Vp, body.faces))
        flabels.append(lab)
        colours.append(np.array([SKIN, PALETTE_TOP[k % len(PALETTE_TOP)], PALETTE_BOTTOM[k % len(PALETTE_BOTTOM)]]))
        labels.append(f"{OUTFITS[o]} · {gen}")
    return meshes, flabels, colours, labels


def render_grid(out: str, body_path: str = DEFAULT_BODY, seed: int = 0, size=(2300, 2200), view: str = "front",
                cells=None, rows: int = 4) -> None:
    """Render :func:`grid_meshes` to ``out`` with ``scripts/render_meshes.py``'s ``render()`` (in a
    subprocess, as it resets the bpy session), garments coloured."""
    body = Body.load(body_path)
    meshes, flabels, colours, labels = grid_meshes(body, grid_cells(seed) if cells is None else cells)
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "grid.npz")
        data = {"faces": body.faces, "vertices": np.stack([m[0] for m in meshes]), "face_labels": np.stack(flabels),
                "colours": np.stack(colours), "labels": np.array(labels), "rows": np.array(rows),
                "size": np.array(size), "view": np.array(view)}
        np.savez(npz, **data)
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        subprocess.run([sys.executable, "-m", "capenet.data.synthetic", "--render-npz", npz, os.path.abspath(out)],
                       check=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")))


def _render_npz(npz: str, out: str) -> None:
    """(subprocess) lay the meshes out with ``render()``, then colour garment faces and render again."""
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from render_meshes import render  # noqa: E402

    import bpy  # noqa: E402

    d = np.load(npz)
    K = len(d["vertices"])
    meshes = [(d["vertices"][k], d["faces"]) for k in range(K)]
    cols = d["colours"]
    render(meshes, out, colors=cols[:, 0], labels=[str(s) for s in d["labels"]], size=tuple(int(x) for x in d["size"]),
           view=str(d["view"]), rows=int(d["rows"]), gap=0.12)
    for k in range(K):
        ob = bpy.data.objects[f"mesh{k}"]
        me = ob.data
        for j in (1, 2):
            mat = bpy.data.materials.new(f"cloth{k}_{j}")
            mat.diffuse_color = (*[float(v) for v in cols[k, j]], 1.0)
            me.materials.append(mat)
        me.polygons.foreach_set("material_index", d["face_labels"][k].astype(np.int32).tolist())
        me.update()
    bpy.ops.render.render(write_still=True)


# ================================================================================ CLI
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m capenet.data.synthetic", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="dataset folder to write")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--body", default=DEFAULT_BODY)
    ap.add_argument("--train-sequences", type=int, default=DEFAULTS["train"])
    ap.add_argument("--test-sequences", type=int, default=DEFAULTS["test"])
    ap.add_argument("--frames", type=int, default=DEFAULTS["frames"], help="frames generated per training sequence (2 dropped at each end)")
    ap.add_argument("--test-frames", type=int, default=DEFAULTS["test_frames"], help="frames generated per test sequence")
    ap.add_argument("--swing", type=float, default=0.0,
                    help="cloth lag behind bone velocity, seconds (default 0: displacements depend on the pose only)")
    ap.add_argument("--grid", help="render a grid of generated frames to this PNG")
    ap.add_argument("--view", default="front", choices=["front", "side", "three-quarter"])
    ap.add_argument("--stats", action="store_true",
                    help="print the pose-dependence (rigid baseline) and style-compactness (PCA) statistics")
    ap.add_argument("--data", help="with --stats: measure pose dependence on this packed dataset")
    ap.add_argument("--render-npz", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.render_npz:
        _render_npz(*a.render_npz)
        return 0
    if not a.out and not a.grid and not a.stats:
        ap.error("give --out DIR, --grid PNG and/or --stats")
    if a.grid:
        render_grid(a.grid, a.body, a.seed, view=a.view)
        print(f"wrote {a.grid}")
    if a.out:
        print(f"building synthetic dataset in {a.out}: {a.train_sequences} train / {a.test_sequences} test "
              f"sequences × {a.frames} / {a.test_frames} frames (seed {a.seed})")
        meta = build_dataset(a.out, a.body, a.seed, a.train_sequences, a.test_sequences, a.frames,
                             swing=a.swing, test_frames_per_seq=a.test_frames)
        print(json.dumps(meta["counts"]))
    if a.stats:
        stats(a.body, a.seed, a.test_sequences, a.test_frames, data=a.data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
