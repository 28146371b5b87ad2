"""Stage two of a motion model: the dynamic head fitted to what the pose-only network misses.

The end-to-end run (:mod:`capenet.train`) trains the static network and the dynamic head
together; on this machine's budget (a few epochs) the head stays near its zero start (about
0.5 mm on a jumping jack), because the static network already explains most of each batch and
the head's gradient is what is left. Here the static network is frozen and the head alone is
fitted to its residuals, as Neural Cloth Simulation trains its dynamic branch apart:

1. every frame's code is the encoder's mean of an *anchor* frame of its sequence (the frame
   itself, and another one: what ``make eval``'s pose dependence decodes, one code per sequence);
2. the frozen network decodes each (anchor code, frame) at dynamics 0: the pose-only clothing;
3. the residual, the simulator's displacements minus that, on the outfit's output mask, is the
   head's target, in millimetres.

The head sees exactly the decoder's inputs (code, pose, motion window, outfit), so the fitted
model runs unchanged in the add-on and at Dynamics 0 is bit for bit the frozen network. With the
residuals held in memory an epoch takes seconds, so the head trains for hundreds of epochs and
the validation split picks the epoch.

Run: ``make dynfit`` (``python -m capenet.dynfit --checkpoint runs/default/best.pt --data
data/simulated --out runs/default/dynfit.pt``) writes ``dynfit.pt``, a checkpoint like any other
(``python -m capenet.export --checkpoint runs/default/dynfit.pt ...`` makes a bundle of it;
``make bundle`` keeps exporting best.pt), ``dynfit.json`` (its curve and numbers) and, beside
them, the residuals (``dynfit_residuals.npz``, reused while the checkpoint is unchanged).
What it measured on the v3 simulation: docs/evaluation.md, "Where this model stands".

``--inertia W`` adds a physics term to the fit (SNUG's inertia, with a spring in place of the
cloth's own energies): per garment vertex, the squared second difference in time of its world
position (the frozen pose-only clothing skinned with the body and its root travel, plus the
head's output), and ``(2π · spring / fps)² ‖h‖²``, a spring of ``--spring`` Hz holding the head's
output to the pose-only clothing; every frame decoded from its sequence's middle frame's code
(:func:`inertia_set`, cached beside the output as ``dynfit_inertia.npz``). The epoch is then
picked by the validation objective (residual + W · that term). Measured: docs/evaluation.md,
History 12.

``--fold W`` adds the training's fold loss (:func:`capenet.losses.fold_loss`, in millimetres): per
garment vertex, | ‖L(static + h)‖ − ‖L(simulator)‖ |, L the uniform mesh Laplacian. L is linear, so
L(static) = L(simulator) − L(target) and the term needs, besides the residuals, only the
simulator's Laplacian per frame (:func:`laplacian_set`, cached as ``dynfit_laplacian.npz``: it
depends on the data alone). The epoch is then picked by residual + W · the term on validation.

``--checkpoint`` also takes the shipped network's weights (``models/weights/*.npz``, what
``make bundle`` keeps in git), so a fresh clone can fit the head without the training run.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from cape_addon.core.atomic import replaced

from .checkpoint import load_state, save_checkpoint
from .config import config_from_dict
from .nn.model import CAPE

#: anchors per frame: the frame's own code, and that of another random frame of its sequence
ANCHORS = 2


def _codes(model, split, batch: int = 32) -> np.ndarray:
    """(N, nz) the encoder's mean for every frame of ``split``."""
    out = []
    with torch.no_grad():
        for s in range(0, len(split), batch):
            x = torch.from_numpy(np.array(split.disp[s:s + batch], np.float32))  # a copy: the memmap is read-only
            out.append(model.encoder(x)[0].numpy())
    return np.concatenate(out)


def anchors(split, rng, middle: bool = False) -> np.ndarray:
    """(N, ANCHORS) frame indices whose codes a frame is decoded with: itself, and another random
    frame of its sequence (with ``middle``, its sequence's middle frame: ``make eval``'s anchor)."""
    idx = np.arange(len(split))
    if middle:
        other = np.empty_like(idx)
        for s in np.unique(split.seq):
            rows = idx[split.seq == s]
            other[rows] = rows[len(rows) // 2]
    else:
        other = split.same_sequence(idx, rng)
    return np.stack([idx, other], 1)


def residuals(model, split, codes, anchor, batch: int = 32, log=print):
    """What the frozen network misses, per (frame, anchor): (inputs (M, n_in) float32,
    targets (M, V·3) float16 millimetres, masks (M, V) bool), M = N·ANCHORS. The decoder runs at
    dynamics 0; the target is zero off the outfit's output mask (the decoder zeroes it there)."""
    dec = model.decoder
    P, D = dec.cfg.pose_dim, dec.cfg.motion_size
    N, V = len(split), split.disp.shape[1]
    M = N * anchor.shape[1]
    X = np.zeros((M, dec.cfg.nz + P + D + split.outfit.shape[1]), np.float32)
    T = np.zeros((M, V * 3), np.float16)
    t0 = time.time()
    rows = np.repeat(np.arange(N), anchor.shape[1])
    anc = anchor.reshape(-1)
    with torch.no_grad():
        for s in range(0, M, batch):
            r, a = rows[s:s + batch], anc[s:s + batch]
            z = torch.from_numpy(codes[a])
            cond = split.pose[r].copy()
            cond[:, P + D] = 0.0  # dynamics 0: the pose-only network
            pose, outfit = torch.from_numpy(cond), torch.from_numpy(split.outfit[r])
            static = dec(z, pose, outfit).numpy()
            gt = np.asarray(split.disp[r], np.float32)
            m = (split.outfit[r] @ dec.out_mask.numpy())[..., None]
            T[s:s + batch] = ((gt * m - static) * 1000).reshape(len(r), -1)
            X[s:s + batch] = np.concatenate([codes[a], split.pose[r][:, :P + D], split.outfit[r]], 1)
            if s // batch % 20 == 0:
                log(f"  residuals {s + len(r)}/{M} ({time.time() - t0:.0f} s)")
    return X, T


def _head_out(head, x):
    """The head's output in millimetres, (B, V·3), from its inputs (B, n_in) (what
    :class:`capenet.nn.model.DynamicHead` computes, before the reshape, times 1000)."""
    return 10.0 * (head.mlp(x) @ head.basis)


def _mask_rows(T, V):
    return np.abs(T.reshape(len(T), V, 3).astype(np.float32)).max(-1) > 0


def evaluate_head(head, X, T, vmask, batch: int = 256) -> tuple[float, float]:
    """(error with the head, error without it): the mean per-vertex distance in mm over the
    ``vmask`` vertices (V,) bool, every row."""
    V = vmask.shape[0]
    e1 = e0 = 0.0
    with torch.no_grad():
        for s in range(0, len(X), batch):
            t = torch.from_numpy(T[s:s + batch].astype(np.float32)).reshape(-1, V, 3)[:, vmask]
            y = _head_out(head, torch.from_numpy(X[s:s + batch])).reshape(-1, V, 3)[:, vmask]
            e1 += float((y - t).norm(dim=-1).mean(1).sum())
            e0 += float(t.norm(dim=-1).mean(1).sum())
    return e1 / len(X), e0 / len(X)


def _load(args):
    """(checkpoint state, config, model in eval mode) of a motion model's checkpoint, or of the
    network weights :func:`capenet.checkpoint.save_weights` kept (``.npz``: the state then holds
    their config, metadata and encoder and decoder, the discriminator at its initialisation)."""
    from .mesh import HIERARCHY_CACHE, cached_hierarchy
    from .data.splits import dataset_body

    body = dataset_body(args.data)
    if args.checkpoint.endswith(".npz"):
        from .checkpoint import check_network_body, read_weights

        model, st = read_weights(args.checkpoint)
        check_network_body(model, body, args.checkpoint, "the data's body")
    else:
        st, model = load_state(args.checkpoint), None
    cfg = config_from_dict(st["config"], st.get("config_path", args.checkpoint))
    if cfg.network.motion_spec() is None:
        raise SystemExit(f"{args.checkpoint}: a pose-only network (no motion input): nothing to fit")
    if model is None:
        model = CAPE(cached_hierarchy(body.vertices, body.faces, HIERARCHY_CACHE), cfg.network)
        model.load_state_dict(st["model"])
    return st, cfg, model.eval()


def _cache_path(args, name: str) -> str:
    """Where a cache of this stage lies: beside the output (or the checkpoint without one)."""
    return os.path.join(os.path.dirname(os.path.abspath(args.out or args.checkpoint)), name)


def _read_cache(path: str, key: str, what: str, log) -> dict | None:
    """The arrays :func:`_write_cache` kept in ``path`` under ``key``; None where there is no
    cache or it was written for another key (checkpoint, data, settings)."""
    if not os.path.isfile(path):
        return None
    with np.load(path) as d:
        if str(d["key"]) != key:
            return None
        log(f"{what} from {path}")
        return {k: d[k] for k in d.files if k != "key"}


def _write_cache(path: str, key: str, arrays: dict, label: str) -> None:
    """Keep ``arrays`` in ``path`` under ``key`` (a kill leaves no half cache)."""
    with replaced(path, label) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, key=np.array(key), **arrays)


def _residual_sets(args, model, spec, log):
    """(Xt, Tt, Xv, Tv): training and validation residuals (:func:`residuals`), computed once
    per checkpoint and kept beside the output (``dynfit_residuals.npz``)."""
    from .data.splits import training_splits

    cache = _cache_path(args, "dynfit_residuals.npz")
    key = f"{os.path.getmtime(args.checkpoint)}:{os.path.abspath(args.data)}:{args.seed}"
    d = _read_cache(cache, key, "residuals", log)
    if d is not None:
        return d["Xt"], d["Tt"], d["Xv"], d["Tv"]
    train, val, _ = training_splits(args.data)
    train.add_motion(spec)
    val.add_motion(spec)
    log(f"codes of {len(train)} training and {len(val)} validation frames")
    rng = np.random.default_rng(args.seed)  # the anchors' own: the epochs draw the same whether cached or not
    Xt, Tt = residuals(model, train, _codes(model, train), anchors(train, rng), log=log)
    Xv, Tv = residuals(model, val, _codes(model, val), anchors(val, rng, middle=True), log=log)
    _write_cache(cache, key, {"Xt": Xt, "Tt": Tt, "Xv": Xv, "Tv": Tv}, "residual cache")
    return Xt, Tt, Xv, Tv


def inertia_set(model, split, body, garment: np.ndarray, batch: int = 32, log=print) -> dict:
    """What the inertia term (``--inertia``) needs of ``split``, every frame decoded from its
    sequence's middle frame's code (one code per sequence, as make eval decodes): the head's
    inputs ``X`` (N, n_in); per garment vertex (``garment`` (V,) bool) its blended skinning
    rotation ``R`` (N, G, 3, 3) and the world position of the frozen pose-only clothing
    ``known`` = LBS(rest + static) + root translation (N, G, 3) mm; the outfit's output mask
    ``mask`` (N, G); and ``triplets`` (M,): the frames t whose t − 1 and t − 2 are of its sequence.
    World, body frame, millimetres."""
    from cape_addon.core.body import blend_transforms, forward_kinematics

    dec = model.decoder
    P, D = dec.cfg.pose_dim, dec.cfg.motion_size
    N = len(split)
    idx = np.arange(N)
    codes = _codes(model, split)[anchors(split, None, middle=True)[:, 1]]
    g = np.flatnonzero(garment)
    G = forward_kinematics(body.joints, body.parents, split._rot.reshape(N, 24, 3, 3))
    A = blend_transforms(body.weights[g], G).astype(np.float32)  # (N, G, 3, 4)
    known = np.zeros((N, len(g), 3), np.float32)
    t0 = time.time()
    with torch.no_grad():
        for s_ in range(0, N, batch):
            r = idx[s_:s_ + batch]
            cond = split.pose[r].copy()
            cond[:, P + D] = 0.0
            static = dec(torch.from_numpy(codes[r]), torch.from_numpy(cond), torch.from_numpy(split.outfit[r])).numpy()[:, g]
            pts = body.vertices[g][None] + static
            known[r] = (np.einsum("bvik,bvk->bvi", A[r, :, :, :3], pts) + A[r, :, :, 3] + split._trans[r, None]) * 1000
            if s_ // batch % 20 == 0:
                log(f"  inertia set {s_ + len(r)}/{N} ({time.time() - t0:.0f} s)")
    seq = split.seq
    triplets = np.flatnonzero((idx >= 2) & (seq == np.roll(seq, 1)) & (seq == np.roll(seq, 2)))
    X = np.concatenate([codes, split.pose[:, :P + D], split.outfit], 1).astype(np.float32)
    mask = (split.outfit @ dec.out_mask.numpy())[:, g].astype(np.float32)
    return {"X": X, "R": np.ascontiguousarray(A[..., :3]), "known": known, "mask": mask, "triplets": triplets, "g": g}


def _inertia_sets(args, model, spec, garment: np.ndarray, log) -> tuple[dict, dict]:
    """(training, validation) :func:`inertia_set` with the data's frame rate (``fps``), computed
    once per checkpoint, dataset and garment and kept beside the output (``dynfit_inertia.npz``),
    like the residuals."""
    cache = _cache_path(args, "dynfit_inertia.npz")
    key = f"{os.path.getmtime(args.checkpoint)}:{os.path.abspath(args.data)}:{int(garment.sum())}:with-fps"
    d = _read_cache(cache, key, "inertia sets", log)
    if d is not None:
        return tuple({k[2:]: v for k, v in d.items() if k.startswith(p)} for p in ("t_", "v_"))
    from .data.splits import dataset_body, training_splits

    body = dataset_body(args.data)
    train, val, _ = training_splits(args.data)
    sets = []
    for sp in (train, val):
        sp.add_motion(spec)
        sets.append(dict(inertia_set(model, sp, body, garment, log=log), fps=np.array(float(sp.meta.get("fps", 30.0)))))
    _write_cache(cache, key, {**{f"t_{k}": v for k, v in sets[0].items()}, **{f"v_{k}": v for k, v in sets[1].items()}},
                 "inertia cache")
    return sets[0], sets[1]


def laplacian_set(split, out_mask: np.ndarray, edges: np.ndarray, batch: int = 64) -> np.ndarray:
    """(N, V, 3) float16 mm: the uniform mesh Laplacian (:func:`capenet.losses.uniform_laplacian`
    over ``edges`` (E, 2)) of every frame's simulated displacements on the outfit's output mask
    (``out_mask`` (n_outfits, V)), what :func:`residuals` takes its targets from."""
    from .losses import uniform_laplacian

    N, V = len(split), split.disp.shape[1]
    out = np.zeros((N, V, 3), np.float16)
    e = torch.from_numpy(np.asarray(edges, np.int64))
    for s in range(0, N, batch):
        m = (split.outfit[s:s + batch] @ out_mask)[..., None]
        d = torch.from_numpy((np.asarray(split.disp[s:s + batch], np.float32) * m * 1000).astype(np.float32))
        out[s:s + batch] = uniform_laplacian(d, e).numpy()
    return out


def _laplacian_sets(args, out_mask: np.ndarray, log) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(training, validation) :func:`laplacian_set` and the mesh edges (E, 2), computed once per
    dataset and kept beside the output (``dynfit_laplacian.npz``)."""
    from cape_addon.core.geometry import mesh_edges

    from .data.splits import dataset_body, training_splits

    edges = mesh_edges(dataset_body(args.data).faces)
    cache = _cache_path(args, "dynfit_laplacian.npz")
    key = f"{os.path.abspath(args.data)}:{os.path.getmtime(os.path.join(args.data, 'train_disp.npy'))}:{len(edges)}"
    d = _read_cache(cache, key, "simulator Laplacians", log)
    if d is not None:
        return d["t"], d["v"], edges
    train, val, _ = training_splits(args.data)
    t, v = laplacian_set(train, out_mask, edges), laplacian_set(val, out_mask, edges)
    _write_cache(cache, key, {"t": t, "v": v}, "Laplacian cache")
    return t, v, edges


def fold_terms(h: torch.Tensor, target: torch.Tensor, lap_sim: torch.Tensor, edges: torch.Tensor,
               vmask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The fold loss of static + head against the simulator, from the head's output ``h`` and its
    target ``target`` (the residual; both (B, V, 3) mm) and the simulator's Laplacian ``lap_sim``
    (B, V, 3) mm: L(static + h) = lap_sim − L(target) + L(h). The head's output is zeroed where
    the target is (off the outfit's output mask, as the decoder zeroes it). Returns ((B, G) the
    per-vertex | ‖L(static + h)‖ − ‖L(simulator)‖ |, (B, G) ‖L(static + h)‖) on the ``vmask``
    (V,) vertices, mm."""
    from .losses import uniform_laplacian

    h = h * (target.abs().amax(-1, keepdim=True) > 0)
    lp = lap_sim + uniform_laplacian(h - target, edges)
    lp = (lp.pow(2).sum(-1) + 1e-12).sqrt()[:, vmask]
    return (lp - lap_sim.norm(dim=-1)[:, vmask]).abs(), lp


def fold_scores(head, X, T, lap, edges, vmask, batch: int = 128) -> dict:
    """Validation of the fold term: ``val_fold_mm`` its mean (mm) and ``val_folds`` the mean
    ‖L(static + h)‖ over the simulator's on the ``vmask`` vertices (make eval's fold ratio);
    ``lap`` (N, V, 3) the simulator's Laplacian per frame, the rows of ``X``/``T`` ANCHORS per frame."""
    V = vmask.shape[0]
    e = torch.from_numpy(np.asarray(edges, np.int64))
    vm = torch.from_numpy(vmask)
    gap = pred = sim = 0.0
    with torch.no_grad():
        for s in range(0, len(X), batch):
            t = torch.from_numpy(T[s:s + batch].astype(np.float32)).reshape(-1, V, 3)
            h = torch.zeros_like(t) if head is None else _head_out(head, torch.from_numpy(X[s:s + batch])).reshape(-1, V, 3)
            ls = torch.from_numpy(lap[np.arange(s, s + len(t)) // ANCHORS].astype(np.float32))
            g, lp = fold_terms(h, t, ls, e, vm)
            gap += float(g.mean(1).sum())
            pred += float(lp.mean(1).sum())
            sim += float(ls.norm(dim=-1)[:, vm].mean(1).sum())
    return {"val_fold_mm": gap / len(X), "val_folds": pred / max(sim, 1e-12)}


def inertia_terms(head, ins: dict, t: np.ndarray, kappa: float = 0.0) -> torch.Tensor:
    """(len(t), G) per garment vertex at frames ``t`` (of :func:`inertia_set`), in mm² per
    frame²: the squared norm of the second difference in time of its world position, the head's
    output h added at dynamics 1 (masked like the decoder's), plus ``kappa`` · ‖h‖² at t, a
    spring holding the cloth to the pose-only clothing. Divided by m / Δt², the two are a mass's
    inertia and a spring's energy, with kappa = (ω Δt)² for the spring's angular frequency ω."""
    rows = np.stack([t - 2, t - 1, t], 1).reshape(-1)
    x = torch.from_numpy(ins["known"][rows])
    h = None
    if head is not None:  # None: the frozen pose-only clothing alone
        h = _head_out(head, torch.from_numpy(ins["X"][rows])).reshape(len(rows), -1, 3)[:, torch.from_numpy(ins["g"])]
        h = h * torch.from_numpy(ins["mask"][rows])[..., None]
        x = x + torch.einsum("bvij,bvj->bvi", torch.from_numpy(ins["R"][rows]), h)
    x = x.reshape(len(t), 3, -1, 3)
    a = x[:, 2] - 2 * x[:, 1] + x[:, 0]
    out = (a * a).sum(-1)
    if h is not None and kappa:
        out = out + kappa * (h.reshape(len(t), 3, -1, 3)[:, 2] ** 2).sum(-1)
    return out


def inertia_mean(head, ins: dict, kappa: float = 0.0, batch: int = 64) -> float:
    """The mean over triplets and garment vertices of :func:`inertia_terms`."""
    tot = 0.0
    with torch.no_grad():
        for s in range(0, len(ins["triplets"]), batch):
            tot += float(inertia_terms(head, ins, ins["triplets"][s:s + batch], kappa).mean(1).sum())
    return tot / max(len(ins["triplets"]), 1)


def _kappa(args, fps: float) -> float:
    """(ω Δt)² of ``--spring`` (Hz) at the data's frame rate."""
    return float((2 * np.pi * args.spring / fps) ** 2)


def _input_map(cfg, Xt, inputs: str, standardize: bool):
    """(mean, scale) with x' = (x − mean) · scale the head's training input: standardised
    (with ``standardize``) and zero on the groups (z, pose, motion, outfit) not in ``inputs``."""
    n = cfg.network
    P, D, nz = n.pose_dim, n.motion_size, n.nz
    groups = {"z": slice(0, nz), "pose": slice(nz, nz + P), "motion": slice(nz + P, nz + P + D),
              "outfit": slice(nz + P + D, Xt.shape[1])}
    keep = np.zeros(Xt.shape[1], np.float32)
    for g in inputs.split(","):
        keep[groups[g]] = 1.0
    if not standardize:
        return np.zeros_like(keep), keep
    return (Xt.mean(0) * keep).astype(np.float32), (keep / (Xt.std(0) + 1e-6)).astype(np.float32)


def _fold_inputs(head, mean, scale) -> None:
    """Fold x' = (x − mean) · scale into the head's first layer: the head then takes the
    decoder's own inputs (what the add-on feeds it)."""
    with torch.no_grad():
        lin = head.mlp[0]
        w = lin.weight * torch.from_numpy(scale)
        lin.bias.sub_(w @ torch.from_numpy(mean))
        lin.weight.copy_(w)


def _epoch(head, opt, Xt, Tt, gmask, V, args, rng, ins: dict | None = None, lap: tuple | None = None) -> float:
    """One pass over the residuals in random batches; with ``ins`` (:func:`inertia_set`) each
    step adds ``args.inertia`` × the mean inertia term of as many random triplets, with ``lap``
    (the simulator's Laplacian per frame (N, V, 3) and the edges, :func:`laplacian_set`)
    ``args.fold`` × the batch's fold loss (:func:`fold_terms`). Returns the mean data loss."""
    perm, tot = rng.permutation(len(Xt)), 0.0
    trip = ins["triplets"] if ins is not None else None
    for s in range(0, len(perm), args.batch):
        b = np.sort(perm[s:s + args.batch])
        x = torch.from_numpy(Xt[b])
        tt = torch.from_numpy(Tt[b].astype(np.float32)).reshape(len(b), V, 3)
        h = _head_out(head, x).reshape(len(b), V, 3)
        d = h[:, gmask] - tt[:, gmask]
        loss = (d.norm(dim=-1) if args.loss == "l2norm" else d.abs().sum(-1)).mean()
        tot += float(loss.detach()) * len(b)
        if lap is not None:  # rows are (frame, anchor) pairs, ANCHORS per frame
            ls = torch.from_numpy(lap[0][b // ANCHORS].astype(np.float32))
            loss = loss + args.fold * fold_terms(h, tt, ls, lap[1], gmask)[0].mean()
        if trip is not None:
            loss = loss + args.inertia * inertia_terms(head, ins, trip[rng.integers(0, len(trip), args.batch // 3)],
                                                       ins["kappa"]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return tot / len(Xt)


def fit(args) -> dict:
    """Fit the head (see the module docstring); returns the report (and writes ``args.out``)."""
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    log = print if args.verbose else (lambda *_: None)
    st, cfg, model = _load(args)
    if args.out:  # the caches go beside it, before it is written
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    Xt, Tt, Xv, Tv = _residual_sets(args, model, cfg.network.motion_spec(), log)
    V = Tt.shape[1] // 3
    head = model.decoder.dynamic
    garment = _mask_rows(Tv, V).any(0) | _mask_rows(Tt[::7], V).any(0)
    before, base_val = evaluate_head(head, Xv, Tv, garment)  # the checkpoint's own head, and none
    log(f"validation: pose-only residual {base_val:.3f} mm, with the checkpoint's head {before:.3f} mm")
    if args.reinit:
        for m in head.mlp:
            if isinstance(m, torch.nn.Linear):
                m.reset_parameters()
        torch.nn.init.zeros_(head.mlp[-1].weight)
        torch.nn.init.zeros_(head.mlp[-1].bias)
        mean, scale = _input_map(cfg, Xt, args.inputs, bool(args.standardize))
        Xt, Xv = (Xt - mean) * scale, (Xv - mean) * scale
    ins_t = ins_v = None
    if args.inertia > 0:
        ins_t, ins_v = _inertia_sets(args, model, cfg.network.motion_spec(), garment, log)
        ins_t["kappa"] = ins_v["kappa"] = _kappa(args, float(ins_t.pop("fps")))
        ins_v.pop("fps")
        if args.reinit:
            for ins in (ins_t, ins_v):
                ins["X"] = ((ins["X"] - mean) * scale).astype(np.float32)
        log(f"inertia: {len(ins_t['triplets'])} training triplets; validation {inertia_mean(None, ins_v):.3f} mm² "
            "per frame² without the head")
    lap_t = lap_v = edges = None
    if args.fold > 0:
        lap_t, lap_v, edges = _laplacian_sets(args, model.decoder.out_mask.numpy(), log)
        f0 = fold_scores(None, Xv, Tv, lap_v, edges, garment)
        log(f"folds: validation {f0['val_folds']:.1%} of the simulator's without the head (fold loss {f0['val_fold_mm']:.3f} mm)")
    for p in model.parameters():
        p.requires_grad_(False)
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head.parameters(), lr=args.lr, weight_decay=args.weight_decay)

    def scores() -> dict:
        """Validation: the data error (mm), and with --inertia the inertia term and the objective."""
        out = {"val_mm": evaluate_head(head, Xv, Tv, garment)[0]}
        if ins_v is not None:
            out["val_inertia"] = inertia_mean(head, ins_v, ins_v["kappa"])
        if lap_v is not None:
            out.update(fold_scores(head, Xv, Tv, lap_v, edges, garment))
        if ins_v is not None or lap_v is not None:
            out["val_objective"] = (out["val_mm"] + args.inertia * out.get("val_inertia", 0.0)
                                    + args.fold * out.get("val_fold_mm", 0.0))
        return out

    key = "val_objective" if (ins_v is not None or lap_v is not None) else "val_mm"  # what picks the epoch
    best = {"epoch": 0, **scores()}
    best_state = {k: v.clone() for k, v in head.state_dict().items()}
    curve, bad, t0, gmask = [], 0, time.time(), torch.from_numpy(garment)
    for epoch in range(1, args.epochs + 1):
        tr = _epoch(head, opt, Xt, Tt, gmask, V, args, rng, ins_t,
                    None if lap_t is None else (lap_t, torch.from_numpy(edges)))
        sc = scores()
        curve.append({"epoch": epoch, "train_mm": tr, **sc})
        log(f"epoch {epoch}: train {tr:.3f}, " + ", ".join(f"{k} {v:.3f}" for k, v in sc.items())
            + f" (pose-only {base_val:.3f} mm) {time.time() - t0:.0f} s")
        if sc[key] < best[key] - 1e-4:
            best, bad = {"epoch": epoch, **sc}, 0
            best_state = {k: v.clone() for k, v in head.state_dict().items()}
        else:
            bad += 1
            if bad >= args.patience:
                break
    head.load_state_dict(best_state)
    if args.reinit:
        _fold_inputs(head, mean, scale)
    report = {"checkpoint": os.path.relpath(args.checkpoint), "epochs_run": len(curve), "best": best,
              "val_pose_only_mm": base_val, "val_checkpoint_head_mm": before, "curve": curve, "lr": args.lr,
              "loss": args.loss, "inputs": args.inputs, "standardize": bool(args.standardize), "inertia": args.inertia,
              "fold": args.fold, **({"val_folds_pose_only": f0["val_folds"]} if lap_v is not None else {}),
              **({"val_inertia_pose_only": inertia_mean(None, ins_v), "spring_hz": args.spring} if ins_v is not None else {}),
              "anchors": "the frame's own code and another random frame's (train); the sequence's middle frame's (val)",
              "seconds": round(time.time() - t0, 1)}
    if args.out:
        meta = dict(st.get("meta", {}), dynfit={k: v for k, v in report.items() if k != "curve"})
        # what a bundle exported from it records (the manifest's provenance): the stage and its numbers
        meta["provenance"] = dict(meta.get("provenance", {}), dynfit={
            "from": report["checkpoint"], "reinit": bool(args.reinit), "fold": args.fold, "inertia": args.inertia,
            "epochs_run": report["epochs_run"], "best": best, "val_pose_only_mm": base_val,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S")})
        save_checkpoint(args.out, dict(st, model=model.state_dict(), meta=meta))
        with replaced(os.path.splitext(args.out)[0] + ".json", "report") as tmp, open(tmp, "w") as f:
            json.dump(report, f, indent=1)
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True,
                    help="the trained motion model (runs/default/best.pt), or its kept weights (models/weights/*.npz)")
    ap.add_argument("--data", required=True, help="the packed dataset it was trained on")
    ap.add_argument("--out", default="", help="the checkpoint to write, with the fitted head")
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--loss", choices=("l2norm", "l1"), default="l2norm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--inputs", default="z,pose,motion,outfit", help="the head's inputs it may use (the others get zero weight)")
    ap.add_argument("--standardize", type=int, default=1, help="standardise the head's inputs (folded into its first layer)")
    ap.add_argument("--reinit", type=int, default=1, help="start the head afresh (1) or from the checkpoint's (0)")
    ap.add_argument("--weight-decay", type=float, default=0.0)
    ap.add_argument("--inertia", type=float, default=0.0,
                    help="weight (per mm² per frame²) of the inertia term: the squared second difference in time of every "
                         "garment vertex's world position, the head's output included (0: none)")
    ap.add_argument("--spring", type=float, default=3.0,
                    help="with --inertia: the frequency (Hz) of the spring that holds the head's output to zero "
                         "(adds (2π·spring/fps)² · ‖h‖² to the inertia term)")
    ap.add_argument("--fold", type=float, default=0.0,
                    help="weight of the training's fold loss (capenet.losses.fold_loss, mm) of the pose-only clothing "
                         "plus the head against the simulator (0: none)")
    ap.add_argument("--quiet", dest="verbose", action="store_false")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)
    fit(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
