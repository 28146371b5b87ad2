"""The shipped default bundle does what its manifest says, re-measured quickly: auto-encoding on
stored simulated test frames against ``metrics.eval``, the outfit label deciding the garment, the
output depending on outfit and code, the encoder's round trip. An all-zero or random decoder, or
a bundle whose manifest numbers are not its own, fails here."""
import os

import numpy as np
import pytest

from cape_addon.core.body import pose_features
from cape_addon.core.bundle import load_bundle
from cape_addon.core.dressing import fit_strength
from cape_addon.core.npzio import load_npz
from cape_addon.core.runtime import Decoder, encode, outfit_one_hot, sample_z

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLE = os.path.join(ROOT, "models", "cape-anny-default")


@pytest.fixture(scope="module")
def shipped():
    b = load_bundle(BUNDLE)
    if not b.trained:
        pytest.skip("the shipped bundle is an untrained placeholder")
    return b


@pytest.fixture(scope="module")
def frames(shipped):
    """The stored test frames with their decoder inputs: pose, and for a motion bundle the motion
    input of each frame from its stored window (through condition_sequence, as make eval)."""
    from cape_addon.core.conditioning import condition_sequence

    d = load_npz(os.path.join(ROOT, "tests", "data", "sim_test_frames.npz"))
    d["disp"] = d["disp"].astype(np.float32)
    d["pose"] = pose_features(d["rot"].reshape(len(d["rot"]), 24, 3, 3))
    d["motion"] = None
    if shipped.motion is not None:
        W = d["window_rot"].shape[1]
        d["motion"] = np.concatenate([condition_sequence(shipped, w.reshape(W, 24, 3, 3), t, float(d["fps"][0]),
                                                         frames=[W - 1])["motion"]
                                      for w, t in zip(d["window_rot"], d["window_trans"])])
    return d


def _regions(frames, names):
    """Forearms and shins as these frames show them: clothed in every long-sleeved (long-legged)
    frame and in none of the short ones."""
    moved = np.linalg.norm(frames["disp"], axis=-1) > 2e-3
    lab = frames["clo_label"].argmax(1)
    long_s = np.array([names[k].startswith("long") for k in lab])
    long_l = np.array([names[k].endswith("long") for k in lab])
    return {"forearms": moved[long_s].all(0) & ~moved[~long_s].any(0), "shins": moved[long_l].all(0) & ~moved[~long_l].any(0)}


def test_auto_encoding_on_stored_test_frames_matches_the_manifest(shipped, frames):
    ev = shipped.manifest["metrics"]["eval"]
    mu, _ = encode(shipped, frames["disp"])
    rec = Decoder(shipped).decode(mu, frames["pose"], frames["clo_label"], motion=frames["motion"])
    clothing = np.abs(frames["disp"]).max(axis=(0, 2)) > 1e-4
    err = np.linalg.norm(rec - frames["disp"], axis=-1)[:, clothing].mean() * 1000
    nothing = np.linalg.norm(frames["disp"], axis=-1)[:, clothing].mean() * 1000
    assert err < 0.4 * nothing, (err, nothing)  # far better than no clothing at all
    assert 0.5 * ev["cape"]["ae_clothing_mm"] < err < 1.6 * ev["cape"]["ae_clothing_mm"], (err, ev["cape"]["ae_clothing_mm"])
    # never-clothed vertices (head, hands, feet: skinned mostly to those joints) fixed at zero
    names = np.array(shipped.body.joint_names)
    bare = np.isin(names[shipped.body.weights.argmax(1)], ["Head", "L_Hand", "R_Hand", "L_Foot", "R_Foot"])
    assert bare.sum() > 1000 and np.abs(rec[:, bare]).max() == 0.0


def test_the_outfit_label_decides_the_garment(shipped, frames):
    from capenet.evaluate import follows_label

    names = list(shipped.outfits)
    regions = _regions(frames, names)
    assert regions["forearms"].sum() > 100 and regions["shins"].sum() > 100
    n = 20
    Z = np.stack([sample_z(500 + s, shipped.latent_size) for s in range(n)])
    pose = frames["pose"][np.arange(n) % len(frames["pose"])]
    dec = Decoder(shipped)
    ok = [follows_label(dec.decode(Z, pose, outfit_one_hot(shipped, name, n)), np.full(n, k), regions, names)
          for k, name in enumerate(names)]
    assert np.mean(ok) >= 0.9, [float(np.mean(o)) for o in ok]


def test_the_output_depends_on_outfit_and_code(shipped, frames):
    dec = Decoder(shipped)
    pose = frames["pose"][:1]
    z0, z1 = sample_z(1, shipped.latent_size)[None], sample_z(2, shipped.latent_size)[None]
    by_outfit = [dec.decode(z0, pose, outfit_one_hot(shipped, name, 1))[0] for name in shipped.outfits]
    long_legs = np.linalg.norm(by_outfit[shipped.outfits.index("longlong")] - by_outfit[shipped.outfits.index("shortshort")], axis=-1)
    assert np.percentile(long_legs, 95) > 5e-3  # trousers and sleeves where the short outfit has none
    other = dec.decode(z1, pose, outfit_one_hot(shipped, shipped.outfits[0], 1))[0]
    moved = np.linalg.norm(by_outfit[0], axis=-1) > 1e-3
    assert np.linalg.norm(other - by_outfit[0], axis=-1)[moved].mean() > 1e-3  # another code, another style


def test_the_motion_moves_the_cloth_and_dynamics_0_is_the_pose_only_part(shipped, frames):
    """The shipped model's dynamic part adds a visible amount on the garment at these frames (each
    picked where its window moves most), scales with Dynamics, and is absent at Dynamics 0."""
    if shipped.motion is None:
        pytest.skip("the shipped bundle has no motion input")
    dec = Decoder(shipped)
    mu, _ = encode(shipped, frames["disp"])
    args = (mu, frames["pose"], frames["clo_label"])
    at = {a: dec.decode(*args, motion=frames["motion"], dynamics=a) for a in (0.0, 1.0, 2.0)}
    np.testing.assert_array_equal(at[0.0], dec.decode(*args))  # no window: the pose-only part
    clothing = np.abs(frames["disp"]).max(axis=(0, 2)) > 1e-4
    added = np.linalg.norm(at[1.0] - at[0.0], axis=-1)[:, clothing]
    assert added.mean() > 1e-4, added.mean() * 1000  # measured 0.28 mm on average on the garment (v3)
    np.testing.assert_allclose(at[2.0] - at[0.0], 2 * (at[1.0] - at[0.0]), atol=2e-5)


def test_encode_round_trip_and_strength(shipped, frames):
    """A decoded garment, encoded by the shipped encoder and decoded again, comes back within a
    few millimetres on its garment vertices; a garment at 0.7 of its strength is estimated so."""
    dec = Decoder(shipped)
    names = shipped.outfits
    Z = np.stack([sample_z(40 + s, shipped.latent_size) for s in range(4)])
    oh = np.eye(len(names), dtype=np.float32)
    pose = np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (4, len(shipped.condition_joints)))
    g = dec.decode(Z, pose, oh)
    mu, _ = encode(shipped, g)
    back = dec.decode(mu, pose, oh)
    garment = np.linalg.norm(g, axis=-1) > 2e-3
    err = np.linalg.norm(back - g, axis=-1)[garment].mean()
    assert err < 4e-3, err * 1000
    assert abs(fit_strength(g[0], 0.7 * g[0]) - 0.7) < 1e-4
