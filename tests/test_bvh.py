"""scripts/bvh_to_posefile.py: BVH motion capture to an SMPL-style pose file, on small synthetic
BVH texts written here (an SMPL-shaped skeleton with Mixamo-style joint names, its rest pose
the default body's joints in centimetres): a known rotation comes out as that SMPL joint's
axis-angle, a rest pose other than the T-pose is corrected, the root translation is scaled and
resampled, bad input is refused with one line and nothing written, and the output (and the
committed CMU clip, docs/motions/) reads with the add-on's pose-file reader. No bpy."""
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from cape_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, forward_kinematics, posed_joint_positions
from cape_addon.core.posefile import read_pose_file
from cape_addon.core.rotations import axis_angle_to_matrix

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "bvh_to_posefile.py")
CLIP = os.path.join(ROOT, "docs", "motions", "cmu_131_01_dance.npz")
J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
#: the synthetic skeleton's BVH name for each SMPL joint (Mixamo style, without the namespace)
BVH_NAMES = {"Pelvis": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Spine3": "Spine2", "Neck": "Neck", "Head": "Head"}
for _s, _S in (("L", "Left"), ("R", "Right")):
    BVH_NAMES.update({f"{_s}_Hip": f"{_S}UpLeg", f"{_s}_Knee": f"{_S}Leg", f"{_s}_Ankle": f"{_S}Foot",
                      f"{_s}_Foot": f"{_S}ToeBase", f"{_s}_Collar": f"{_S}Shoulder", f"{_s}_Shoulder": f"{_S}Arm",
                      f"{_s}_Elbow": f"{_S}ForeArm", f"{_s}_Wrist": f"{_S}Hand", f"{_s}_Hand": f"{_S}HandIndex1"})
ROOT_CHANNELS = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
CHANNELS = "CHANNELS 3 Zrotation Xrotation Yrotation"


@pytest.fixture(scope="module")
def b2p():
    spec = importlib.util.spec_from_file_location("bvh_to_posefile_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def rest(b2p):
    """(24, 3) the default body's rest joints, metres, SMPL frame (what the script uses)."""
    return b2p.load_rest_joints(b2p.DEFAULT_BODY)


def rot(axis: str, deg) -> np.ndarray:
    """(..., 3, 3) rotation about a coordinate axis, degrees (written out, not the project's)."""
    a = np.radians(np.asarray(deg, dtype=np.float64))
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    m = {"X": [o, z, z, z, c, -s, z, s, c], "Y": [c, z, s, z, o, z, -s, z, c], "Z": [c, -s, z, s, c, z, z, z, o]}[axis]
    return np.stack(m, -1).reshape(a.shape + (3, 3))


def zxy_degrees(R: np.ndarray) -> np.ndarray:
    """(..., 3) BVH channel values (Zrotation, Xrotation, Yrotation), degrees, with R = Rz Rx Ry."""
    x = np.arcsin(np.clip(R[..., 2, 1], -1, 1))
    y = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    z = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    return np.degrees(np.stack([z, x, y], -1))


def bvh_text(offsets, local=None, root_pos=None, fps=30.0, frames=2, names=None) -> str:
    """A BVH of the SMPL-shaped skeleton: ``offsets`` (24, 3) each joint's offset from its parent
    (BVH units), ``local`` (F, 24, 3, 3) local rotations (default identity), ``root_pos`` (F, 3)
    the root's position channels (default 0); ``names`` replaces BVH joint names."""
    local = np.tile(np.eye(3), (frames, 24, 1, 1)) if local is None else local
    F = len(local)
    root_pos = np.zeros((F, 3)) if root_pos is None else root_pos
    names = {**BVH_NAMES, **(names or {})}
    lines, order = ["HIERARCHY"], []

    def write(j, ind):
        order.append(j)
        lines.extend([f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[SMPL_JOINT_NAMES[j]]}", ind + "{",
                      f"{ind}\tOFFSET {' '.join(f'{v:.12g}' for v in offsets[j])}", ind + "\t" + (ROOT_CHANNELS if j == 0 else CHANNELS)])
        children = [c for c, p in enumerate(SMPL_PARENTS) if p == j]
        for c in children:
            write(c, ind + "\t")
        if not children:
            lines.extend([ind + "\tEnd Site", ind + "\t{", ind + "\t\tOFFSET 0.0 3.0 0.0", ind + "\t}"])
        lines.append(ind + "}")
    write(0, "")
    eul = zxy_degrees(local)
    rows = [np.concatenate([root_pos[f]] + [eul[f, j] for j in order]) for f in range(F)]
    lines += ["MOTION", f"Frames: {F}", f"Frame Time: {1.0 / fps:.8f}"] + [" ".join(f"{v:.12g}" for v in r) for r in rows]
    return "\n".join(lines) + "\n"


def tpose_offsets(rest, A=np.eye(3)) -> np.ndarray:
    """(24, 3) centimetre offsets of the T-pose skeleton, in the axes of a BVH that faces the
    way ``A`` (BVH axes -> SMPL axes) turns onto SMPL's +Z."""
    off = np.array([rest[j] - rest[p] if p >= 0 else np.zeros(3) for j, p in enumerate(SMPL_PARENTS)])
    return 100.0 * off @ A  # rows: A^T v


def bvh_positions(offsets, local, root_pos=None) -> np.ndarray:
    """(F, 24, 3) the BVH's joint positions (written out here, not the script's kinematics)."""
    F = len(local)
    G, P = np.empty_like(local), np.empty((F, 24, 3))
    for j, p in enumerate(SMPL_PARENTS):
        if p < 0:
            G[:, j], P[:, j] = local[:, j], offsets[j] + (0 if root_pos is None else root_pos)
        else:
            G[:, j] = G[:, p] @ local[:, j]
            P[:, j] = P[:, p] + G[:, p] @ offsets[j]
    return P


def smpl_positions(poses, rest) -> np.ndarray:
    """(F, 24, 3) the rest body's joints posed by (F, 72) axis-angle (root at its rest place)."""
    R = axis_angle_to_matrix(poses.reshape(len(poses), 24, 3))
    return posed_joint_positions(rest, forward_kinematics(rest, np.array(SMPL_PARENTS), R))


def bone_directions(X) -> np.ndarray:
    """(F, 23, 3) unit vectors from every joint's parent to it."""
    d = X[:, 1:] - X[:, list(SMPL_PARENTS[1:])]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def convert_text(b2p, tmp_path, text, rest, **kw):
    path = tmp_path / "clip.bvh"
    path.write_text(text)
    return b2p.convert(b2p.read_bvh(str(path)), rest, **kw)


# ------------------------------------------------------------------------------ (a) rotations

@pytest.mark.parametrize("facing", ["+z", "-x"])
def test_a_known_rotation_comes_out_as_that_smpl_joints_axis_angle(b2p, rest, tmp_path, facing):
    """A T-pose BVH (facing +z, or -x: turned into SMPL's frame) with, in frame 1, Rz(30) Rx(20)
    Ry(-45) on its RightArm, Ry(90) on its Hips, Rx(-25) on Spine1; frame 0 all zero: the
    output's R_Shoulder, Pelvis and Spine2 are those rotations (in SMPL's axes), every other
    joint and the whole of frame 0 is zero."""
    A = b2p.FACING[facing]
    local = np.tile(np.eye(3), (2, 24, 1, 1))
    want = {"R_Shoulder": rot("Z", 30) @ rot("X", 20) @ rot("Y", -45), "Pelvis": rot("Y", 90), "Spine2": rot("X", -25)}
    for name, R in want.items():
        local[1, J[name]] = A.T @ R @ A  # the same rotation in the BVH's axes
    seq, info = convert_text(b2p, tmp_path, bvh_text(tpose_offsets(rest, A), local), rest, facing=facing)
    assert info["mapping"]["R_Shoulder"] == "RightArm" and info["mapping"]["Spine2"] == "Spine1"
    assert seq.poses.shape == (2, 72)
    np.testing.assert_allclose(seq.poses[0], 0.0, atol=1e-9)
    got = axis_angle_to_matrix(seq.poses[1].reshape(24, 3))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        np.testing.assert_allclose(got[j], want.get(name, np.eye(3)), atol=1e-9, err_msg=name)


def test_a_hinge_bends_about_smpls_axis_and_a_twisted_one_is_untwisted(b2p, rest, tmp_path):
    """Over 10 frames the left knee bends about +x (SMPL's hinge axis) by 0 to 90 degrees and the
    left elbow about -y turned 30 degrees about the upper arm (a rest frame twisted against
    SMPL's, as CMU's elbows are). The knee comes out as it went in, untwisted; the elbow as a
    pure bend about -y, the twist moved to the shoulder (30 degrees), every bone pointing
    where the BVH's points."""
    th = np.linspace(0, 90, 10)
    local = np.tile(np.eye(3), (10, 24, 1, 1))
    local[:, J["L_Knee"]] = rot("X", th)
    tilted = rot("X", 30)[None] @ rot("Y", -th) @ rot("X", -30)[None]  # about Rx(30) (0, 1, 0), -th
    local[:, J["L_Elbow"]] = tilted
    rest = rest.copy()
    rest[[J["L_Elbow"], J["L_Wrist"], J["L_Hand"]], 1:] = rest[J["L_Shoulder"], 1:]  # the upper arm along +x
    off = tpose_offsets(rest)
    seq, info = convert_text(b2p, tmp_path, bvh_text(off, local), rest)
    aa = seq.poses.reshape(10, 24, 3)
    np.testing.assert_allclose(aa[:, J["L_Knee"]], np.radians(th)[:, None] * [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(aa[:, J["L_Elbow"]], np.radians(th)[:, None] * [0, -1, 0], atol=1e-6)
    assert set(info["twists"]) == {"L_Hip", "L_Shoulder"} and abs(info["twists"]["L_Hip"]) < 1e-6
    assert abs(abs(info["twists"]["L_Shoulder"]) - 30.0) < 1e-6
    np.testing.assert_allclose(bone_directions(smpl_positions(seq.poses, rest)),
                               bone_directions(bvh_positions(off, local)), atol=1e-9)


# --------------------------------------------------------------------------- (b) rest pose

def test_b_a_rest_pose_other_than_the_t_pose_is_corrected(b2p, rest, tmp_path):
    """A BVH whose rest pose has the arms down and the legs 20 degrees apart. Frame 0, all
    channels zero: the output's arms hang down and the legs stand apart, every SMPL bone
    pointing where the BVH's bone points. Frame 1, the channels that lift the BVH's arms and
    close its legs into a T-pose: the output is the body's T-pose (joints at their rest places)."""
    off = tpose_offsets(rest)
    turn = {"L_Shoulder": rot("Z", -90), "R_Shoulder": rot("Z", 90), "L_Hip": rot("Z", 20), "R_Hip": rot("Z", -20)}
    for name, R in turn.items():  # the limb below the joint, turned about it
        for j in b2p._subtree(J[name])[1:]:
            off[j] = R @ off[j]
    local = np.tile(np.eye(3), (2, 24, 1, 1))
    for name, R in turn.items():
        local[1, J[name]] = R.T
    seq, _ = convert_text(b2p, tmp_path, bvh_text(off, local), rest)
    X = smpl_positions(seq.poses, rest)
    d_bvh, d_smpl = bone_directions(bvh_positions(off, local)), bone_directions(X)
    np.testing.assert_allclose(d_smpl, d_bvh, atol=1e-9)
    for side in "LR":  # frame 0: arms down, feet apart
        elbow = d_smpl[0, J[f"{side}_Elbow"] - 1]
        assert elbow[1] < -0.99, elbow
    assert X[0, J["L_Ankle"], 0] - X[0, J["R_Ankle"], 0] > rest[J["L_Ankle"], 0] - rest[J["R_Ankle"], 0] + 0.2
    np.testing.assert_allclose(X[1] - X[1, 0], rest - rest[0], atol=1e-9)  # frame 1: the T-pose
    assert np.abs(seq.poses[1]).max() < 0.04  # not exactly 0: a 1.7 degree twist of the thighs (they lean forward)


# ------------------------------------------------------------------ (c) translation, frame rate

def test_c_root_translation_in_metres_resampled_to_the_fps(b2p, rest, tmp_path, capsys):
    """1 s at 100 fps, in centimetres, of a skeleton 10 % shorter than the body: the root moves
    (10 + 50 t, 90 + 20 t, -30 t) cm and turns 45 t degrees about Y. --unit-scale 0.01 --start
    0.2 --duration 0.5 --fps 30: 16 frames at 30 fps from t = 0.2 s; the translation in metres,
    the first frame above the origin, the lowest foot on the floor (this standing body: the
    lowest frame at height 0); the root's turn at those times. The default unit scale (the
    body's legs over the BVH's) scales the motion to the body's size: 1/90 m per unit. One
    summary line on stdout, progress on stderr."""
    t = np.arange(101) / 100.0
    local = np.tile(np.eye(3), (101, 24, 1, 1))
    local[:, 0] = rot("Y", 45 * t)
    pos = np.stack([10 + 50 * t, 90 + 20 * t, -30 * t], -1)
    bvh = tmp_path / "walk.bvh"
    bvh.write_text(bvh_text(0.9 * tpose_offsets(rest), local, pos, fps=100.0))
    out = tmp_path / "walk.npz"
    args = [str(bvh), str(out), "--unit-scale", "0.01", "--start", "0.2", "--duration", "0.5", "--fps", "30"]
    assert b2p.main(args) == 0
    stdout, stderr = capsys.readouterr()
    assert stdout.count("\n") == 1 and stdout.startswith(f"{out}: 16 frames at 30 fps (0.2 s to 0.7 s of ")
    assert "bvh_to_posefile: read " in stderr and "joint map (SMPL <- BVH): Pelvis <- Hips" in stderr
    seq = read_pose_file(str(out))
    assert seq.poses.shape == (16, 72) and seq.trans.shape == (16, 3) and seq.fps == 30.0
    tt = 0.2 + np.arange(16) / 30.0
    np.testing.assert_allclose(seq.trans, np.stack([0.5 * (tt - 0.2), 0.2 * (tt - 0.2), -0.3 * (tt - 0.2)], -1), atol=1e-9)
    np.testing.assert_allclose(seq.poses[:, :3], np.radians(45 * tt)[:, None] * [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(seq.poses[:, 3:], 0.0, atol=1e-9)
    # the default scale, and -q: the summary alone
    assert b2p.main([str(bvh), str(out), "-q"]) == 0
    stdout, stderr = capsys.readouterr()
    assert "31 frames at 30 fps" in stdout and "0.011111 m per BVH unit" in stdout and stderr == ""
    np.testing.assert_allclose(read_pose_file(str(out)).trans[-1], np.array([0.5, 0.2, -0.3]) / 0.9, atol=1e-9)


# ------------------------------------------------------------------------------ (d) bad input

def _truncated(text):
    return text[:text.rstrip().rfind(" ")] + "\n"


def _frames0(text):
    head = text[:text.index("Frames:")]
    return head + "Frames: 0\nFrame Time: 0.0333333\n"


BAD = [
    ("hello.txt", lambda t: "hello world\n", "not a BVH file (it does not start with HIERARCHY)"),
    ("picture.bvh", lambda t: "\x89PNG\r\n\x1a\n\x00\x00 IHDR", "not a BVH file"),
    ("no_motion.bvh", lambda t: t[:t.index("MOTION")], "no MOTION section"),
    ("no_frames.bvh", _frames0, "no frames (Frames: 0, 0 values)"),
    ("cut.bvh", _truncated, "'Frames: 2' of 75 channels needs 150 values, the file holds 149"),
    ("braces.bvh", lambda t: t.replace("}\nMOTION", "MOTION"), "unbalanced braces"),
    ("no_elbow.bvh", lambda t: t.replace("LeftForeArm", "LeftThing"),
     "cannot map SMPL's joints: L_Elbow (no joint named like LeftForeArm/LeftElbow/lradius/"),
    ("no_elbows.bvh", lambda t: t.replace("ForeArm", "Thing"), "L_Elbow (no joint named like"),
    ("no_head.bvh", lambda t: t.replace("JOINT Head", "JOINT Skull"), "cannot map SMPL's joints: Head (no joint named Head"),
]


def _listing(folder):
    return {p.name: p.read_bytes() if p.is_file() else "folder" for p in folder.iterdir()}


def _refused(b2p, capsys, args, fragment, folder):
    """main(args) exits 1 with one line naming the fragment and leaves ``folder`` as it was."""
    before = _listing(folder)
    assert b2p.main(args) == 1
    stdout, stderr = capsys.readouterr()
    lines = stderr.splitlines()
    assert stdout == "" and lines and lines[-1].startswith("bvh_to_posefile: error: "), stderr
    assert sum("error" in line for line in lines) == 1 and fragment in lines[-1], stderr  # after any progress
    assert _listing(folder) == before  # nothing written, no temporary file left
    return lines[-1]


@pytest.mark.parametrize("name,make,fragment", BAD, ids=[b[0] for b in BAD])
def test_d_bad_bvh_files_are_refused_in_one_line_and_nothing_is_written(b2p, rest, tmp_path, capsys, name, make, fragment):
    bvh = tmp_path / name
    bvh.write_text(make(bvh_text(tpose_offsets(rest))), encoding="latin-1")
    out = tmp_path / "out.npz"
    out.write_bytes(b"the previous pose file")
    err = _refused(b2p, capsys, [str(bvh), str(out)], fragment, tmp_path)
    if name == "no_elbows.bvh":
        assert "R_Elbow (no joint named like RightForeArm/" in err and "The BVH's joints: Hips, LeftUpLeg" in err
    (tmp_path / "fresh").mkdir()
    _refused(b2p, capsys, [str(bvh), str(tmp_path / "fresh" / "new.npz")], fragment, tmp_path / "fresh")


@pytest.mark.parametrize("options,fragment", [
    (["--start", "2"], "--start 2 s lies outside the clip: clip.bvh runs 0 to 1.000 s (31 frames at 30 fps)"),
    (["--start", "-0.5"], "--start -0.5 s lies outside the clip"),
    (["--start", "0.5", "--duration", "1"], "--start 0.5 s + --duration 1 s runs past the clip's end: clip.bvh runs 0 to 1.000 s"),
    (["--duration", "0"], "--duration 0 s must be a positive number of seconds"),
    (["--fps", "0"], "--fps 0 must be in (0, 1000] frames/s"),
    (["--unit-scale", "-1"], "--unit-scale -1 must be a positive number of metres per BVH unit"),
    (["--body", "/nonexistent/body.npz"], "--body /nonexistent/body.npz: no such file"),
])
def test_d_a_window_or_option_outside_the_clip_is_refused(b2p, rest, tmp_path, capsys, options, fragment):
    bvh = tmp_path / "clip.bvh"
    bvh.write_text(bvh_text(tpose_offsets(rest), frames=31))
    out = tmp_path / "out.npz"
    _refused(b2p, capsys, [str(bvh), str(out)] + options, fragment, tmp_path)
    # the edges of the clip are inside it
    assert b2p.main([str(bvh), str(out), "-q", "--start", "1"]) == 0 and len(read_pose_file(str(out)).poses) == 1
    assert b2p.main([str(bvh), str(out), "-q", "--start", "0.5", "--duration", "0.5"]) == 0
    assert len(read_pose_file(str(out)).poses) == 16


def test_d_an_output_that_cannot_be_written_or_does_not_read_back_is_refused(b2p, rest, tmp_path, capsys, monkeypatch):
    """A folder as the output, the input as the output; a written file that the add-on's reader
    refuses is not renamed into place (the reader made to refuse here)."""
    bvh = tmp_path / "clip.bvh"
    bvh.write_text(bvh_text(tpose_offsets(rest)))
    (tmp_path / "folder.npz").mkdir()
    _refused(b2p, capsys, [str(bvh), str(tmp_path / "folder.npz")], "is a folder: give a file name", tmp_path)
    _refused(b2p, capsys, [str(bvh), str(bvh)], "is the input BVH", tmp_path)

    def refuse(path):
        raise b2p.CapeError(f"{os.path.basename(path)}: refused (test)")
    monkeypatch.setattr(b2p, "read_pose_file", refuse)
    _refused(b2p, capsys, [str(bvh), str(tmp_path / "out.npz")], "refused (test)", tmp_path)


def test_d_the_command_exits_1_with_one_line(rest, tmp_path):
    bvh = tmp_path / "bad.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n}\nMOTION\nFrames: 0\nFrame Time: 0.01\n")
    r = subprocess.run([sys.executable, SCRIPT, str(bvh), str(tmp_path / "out.npz")], capture_output=True, text=True)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == f"bvh_to_posefile: error: {bvh}: no frames (Frames: 0, 0 values)\n"
    assert sorted(os.listdir(tmp_path)) == ["bad.bvh"]


# ------------------------------------------------------------------------- (e) the pose files

def test_e_the_output_and_the_committed_clip_read_as_pose_files(b2p, rest, tmp_path):
    """What the script writes reads with cape_addon.core.posefile (and carries its provenance);
    so does the committed CMU clip: 97 frames at 30 fps, plausible joint angles and
    translations, its source and the acknowledgement CMU asks for in the file and in
    docs/motions/README.md."""
    bvh = tmp_path / "clip.bvh"
    bvh.write_text(bvh_text(tpose_offsets(rest), frames=5))
    out = tmp_path / "clip.npz"
    assert b2p.main([str(bvh), str(out), "-q", "--source", "made in a test"]) == 0
    seq = read_pose_file(str(out))
    assert seq.poses.shape == (5, 72) and seq.trans.shape == (5, 3) and seq.fps == 30.0
    with np.load(out) as d:
        assert str(d["source"]) == "made in a test" and str(d["gender"]) == "neutral"  # 0-d, as AMASS has them
        assert d["mocap_framerate"].shape == () and float(d["mocap_framerate"]) == 30.0

    clip = read_pose_file(CLIP)
    assert clip.poses.shape == (97, 72) and clip.trans.shape == (97, 3) and clip.fps == 30.0
    assert np.linalg.norm(clip.poses.reshape(97, 24, 3), axis=-1).max() < np.pi
    assert np.abs(clip.trans).max() < 3.0 and np.abs(clip.trans[0, [0, 2]]).max() < 1e-9
    ack = "The database was created with funding from NSF EIA-0196217."
    with np.load(CLIP) as d:
        assert "mocap.cs.cmu.edu" in str(d["source"]) and ack in str(d["source"])
    readme = open(os.path.join(ROOT, "docs", "motions", "README.md"), encoding="utf-8").read()
    assert "The data used in this project was obtained from mocap.cs.cmu.edu." in readme and ack in readme
    assert "scripts/bvh_to_posefile.py" in readme and "not Apache-2.0" in readme
