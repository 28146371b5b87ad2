"""The command line of the CAPE reader: ``python -m capenet.data.cape --data ... --out ... --smpl-model ...``
(``--help`` lists the options; ``docs/cape-dataset.md`` walks through them)."""
from __future__ import annotations

import argparse
import sys

from ..layout import OUTFITS
from .badframes import MAX_BAD_FRAMES
from .common import CapeDataError, fail
from .convert import DEFAULT_FPS, convert, detect_layout
from .release import DROP_FRAMES, outfit_summary
from .split import plan_raw

__all__ = ["main"]

#: the prefix of the command's progress and error lines
PREFIX = "cape"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m capenet.data.cape",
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


def _dry_run(args) -> int:
    """List the sequences of each phase and what is left out, write nothing."""
    if (args.layout if args.layout != "auto" else detect_layout(args.data)) != "raw":
        raise fail("--dry-run lists raw releases only")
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
        print(outfit_summary(plan.outfits_skipped))
    for s in plan.skipped:
        if not s.get("outfit"):
            print(f"skipped: {s['sequence']}: {s['reason']}")
    return 0


def _summary(out: str, meta: dict) -> None:
    ph = meta["phases"]
    print(f"{out}: {ph['train']['frames']} train frames in {len(ph['train']['sequences'])} sequences, "
          f"{ph['test']['frames']} test frames in {len(ph['test']['sequences'])} sequences, "
          f"{meta['vertex_count']} vertices, {meta['topology_hash']}")
    if meta.get("skipped_outfits"):
        print(outfit_summary(meta["skipped_outfits"]))
    if meta.get("bad_frames", {}).get("count"):
        b = meta["bad_frames"]
        print(f"skipped {b['count']} unreadable or corrupt frames of {b['of_frames']} (meta.json 'bad_frames')")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    log = None if args.quiet else (lambda m: print(f"{PREFIX}: {m}", file=sys.stderr, flush=True))
    try:
        if args.dry_run:
            return _dry_run(args)
        meta = convert(args.data, args.out, layout=args.layout, faces=args.faces, smpl_model=args.smpl_model,
                       subjects=args.subjects, gender=args.gender, split=args.split, test_sequences=args.test_sequences,
                       test_subjects=args.test_subjects, test_fraction=args.test_fraction, seed=args.seed,
                       outfit_map=args.outfit_map, fps=args.fps, template=args.template, drop=args.drop_frames,
                       max_bad_frames=args.max_bad_frames, clothing_verts=args.clothing_verts, pose_jump=args.pose_jump,
                       check_rot=not args.no_rot_check, reuse=not args.force, log=log)
    except (CapeDataError, OSError) as exc:
        print(f"{PREFIX}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    _summary(args.out, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
