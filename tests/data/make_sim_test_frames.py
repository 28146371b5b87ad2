"""Write tests/data/sim_test_frames.npz from a packed simulated dataset's test split (``make simdata``):

    python tests/data/make_sim_test_frames.py data/simulated [--bundle models/cape-anny-default]

16 frames, four sequences per outfit type, one frame each (the one whose window moves most), and
for each the poses and root translations of its motion window (the frames before it, the first
held where the sequence starts earlier), so that the shipped-model tests can feed the decoder
the same motion input as ``make eval``."""
import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from cape_addon.core.bundle import load_bundle  # noqa: E402
from cape_addon.core.npzio import save_npz  # noqa: E402
from capenet.data.layout import read_dataset  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--bundle", default=os.path.join(ROOT, "models", "cape-anny-default"))
    ap.add_argument("--out", default=os.path.join(ROOT, "tests", "data", "sim_test_frames.npz"))
    a = ap.parse_args(argv)
    test = read_dataset(a.data, "test")
    spec = load_bundle(a.bundle, check_networks=False).motion
    fps = float(test.meta.get("fps", 30.0))
    back = spec.frames_back(fps) if spec is not None else 0
    seq, lab = np.asarray(test.seq), np.asarray(test.clo_label).argmax(1)
    picks = []
    for o in range(4):
        for sid in [s for s in np.unique(seq) if lab[seq == s][0] == o][:4]:
            rows = np.flatnonzero(seq == sid)
            speed = np.linalg.norm(np.diff(np.asarray(test.rot[rows], np.float64), axis=0), axis=1)
            picks.append(int(rows[1 + np.argmax(speed[back:]) + back] if len(rows) > back + 1 else rows[-1]))
    win = []
    for k in picks:
        first = np.flatnonzero(seq == seq[k])[0]
        win.append(np.maximum(np.arange(k - back, k + 1), first))  # before the sequence: its first frame held
    win = np.array(win)
    save_npz(a.out, {"disp": np.asarray(test.disp[picks]).astype(np.float16), "rot": np.asarray(test.rot[picks], np.float32),
                     "clo_label": np.asarray(test.clo_label[picks], np.float32), "index": np.array(picks, np.int64),
                     "window_rot": np.asarray(test.rot, np.float32)[win], "window_trans": np.asarray(test.trans, np.float32)[win],
                     "fps": np.array([fps])})
    print(f"wrote {a.out}: {len(picks)} frames, windows of {back + 1} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
