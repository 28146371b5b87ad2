"""Training smoke test on a tiny dataset: a few epochs run, the loss falls, checkpoints resume,
the curve is plotted, and the checkpoint exports to a bundle the add-on loads."""
import json
import os
import tomllib

import numpy as np
import pytest

from cape_addon.core.body import Body
from cape_addon.core.bundle import load_bundle
from capenet.data.layout import Sequence, read_dataset, write_dataset

TINY_NETWORK = """
[network]
nz = 6
enc_channels = [[8], [8, 8], [8, 16], [16, 16]]
enc_out = 4
dec_fc = 4
dec_channels = [16, 8, 8, 8]
disc_channels = [4, 4, 8, 8]
"""
TINY = TINY_NETWORK + """[optim]
optimizer = "adam"
lr = 3e-3
warmup_epochs = 0
warmup_step = 0.0
weight_decay = 0.0
epochs = 3
batch_size = 8
seed = 1
"""


def small_body(body) -> Body:
    """The default body decimated to 600 vertices (its skinning weights renormalised)."""
    from capenet.mesh import DECIMATION_CACHE, cached_decimation

    keep, faces = cached_decimation(body.vertices, body.faces, 600, DECIMATION_CACHE)
    W = body.weights[keep]
    return Body(vertices=body.vertices[keep], faces=faces, joints=body.joints, parents=body.parents,
                joint_names=body.joint_names, weights=W / W.sum(1, keepdims=True), smpl_to_body=body.smpl_to_body)


def write_tiny(out, small: Body, phases: dict) -> None:
    """A packed dataset of ``phases`` ({phase: [Sequence]}) on ``small`` at 30 fps, its body.npz beside."""
    write_dataset(str(out), phases, {"source": "test", "vertex_count": small.n_vertices, "topology_hash": small.topology_hash,
                                     "outfits": ["shortlong", "shortshort", "longshort", "longlong"], "fps": 30})
    small.save(out / "body.npz")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, body):
    small = small_body(body)
    rng = np.random.default_rng(0)
    V = small.vertices

    def seq(k, T=24):
        pose = rng.normal(scale=0.2, size=(T, 72))
        rot = small.smpl_pose_to_rotmats(pose)
        outfit = k % 4
        amp = 0.01 + 0.002 * outfit
        # smooth, pose- and outfit-dependent displacement fields
        disp = np.stack([amp * np.sin(4 * V[:, [2, 0, 1]] + pose[t, 3 * 18:3 * 18 + 3].sum()) for t in range(T)])
        return Sequence(f"s{k}", pose, rot, disp.astype(np.float32), outfit)

    out = tmp_path_factory.mktemp("tiny_data")
    write_tiny(out, small, {"train": [seq(k) for k in range(8)], "val": [seq(k) for k in range(10, 12)],
                            "test": [seq(k) for k in range(8, 10)]})
    cfg = out / "tiny.toml"
    cfg.write_text(TINY)
    return out, cfg


def run_train(data, cfg, run, *extra):
    from capenet.train import main

    return main(["--config", str(cfg), "--data", str(data), "--run", str(run), "--log-every", "2", "--ckpt-every", "5", *extra])


def test_train_resume_plot_export(tiny_data, tmp_path, monkeypatch):
    import capenet.train as train_mod

    data, cfg = tiny_data
    run = tmp_path / "run"
    drawn, real_plot = [], train_mod.plot_curves
    monkeypatch.setattr(train_mod, "plot_curves", lambda d: drawn.append(d) or real_plot(d))
    monkeypatch.setattr(train_mod, "PLOT_EVERY_S", 1e9)  # however slow the machine: no validation is due to redraw
    run_train(data, cfg, run, "--epochs", "2")
    assert drawn == [str(run)]  # two validations since the last drawing: the curves are drawn once, at the end
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file() and (run / "loss.png").is_file()
    rows = [json.loads(l) for l in open(run / "metrics.jsonl")]
    train = [r for r in rows if r["kind"] == "train"]
    val = [r for r in rows if r["kind"] == "val"]
    assert len(val) == 2 and train[-1]["recon"] < train[0]["recon"]
    with pytest.raises(SystemExit, match="pass --resume"):
        run_train(data, cfg, run)
    monkeypatch.setattr(train_mod, "PLOT_EVERY_S", 0.0)  # a long run: every validation redraws them too
    run_train(data, cfg, run, "--resume")  # to the config's 3 epochs
    assert len(drawn) == 1 + 2
    val = [json.loads(l) for l in open(run / "metrics.jsonl") if '"val"' in l]
    assert [v["epoch"] for v in val] == [1, 2, 3]
    # stop mid-epoch and resume to the same place
    run2 = tmp_path / "run2"
    run_train(data, cfg, run2, "--max-steps", "7")
    import torch

    st = torch.load(run2 / "last.pt", weights_only=False)
    assert st["progress"]["global_step"] == 7 and st["progress"]["step"] == 7
    # a run stopped by a limit mid-epoch is validated there, so best.pt has its last steps
    val2 = [json.loads(l) for l in open(run2 / "metrics.jsonl") if '"val"' in l]
    assert [round(v["epoch"], 3) for v in val2] == [round(7 / 24, 3)] and (run2 / "best.pt").is_file()
    run_train(data, cfg, run2, "--resume", "--epochs", "1")
    st = torch.load(run2 / "last.pt", weights_only=False)
    assert st["progress"]["epoch"] == 1 and st["progress"]["global_step"] == 24
    # export the checkpoint; the add-on's loader accepts it
    from capenet.export import main as export_main

    out = tmp_path / "bundle"
    export_main(["--checkpoint", str(run / "best.pt"), "--body", str(data / "body.npz"), "--out", str(out), "--name", "tiny"])
    b = load_bundle(out)
    assert b.trained and b.vertex_count == 600 and b.latent_size == 6
    assert b.manifest["provenance"]["training"]["epochs_done"] >= 1
    assert b.manifest["provenance"]["data"]["train_frames"] == 8 * 24
    # the bundle says what it learned from and how, without the run's (local, maybe scratch) files
    assert b.manifest["provenance"]["data"]["sequences"] == {"train": 8, "val": 2}
    assert b.manifest["provenance"]["training"]["settings"]["optim"]["batch_size"] == tomllib.loads(cfg.read_text())["optim"]["batch_size"]
    # make eval's machinery on the tiny set (the CoMA baseline is optional)
    from capenet.evaluate import evaluate

    rep = evaluate(str(out), str(data), coma_ckpt=None, log=lambda s: None)
    for key in ("ae_mean_mm", "ae_sd_mm", "ae_median_mm", "posedep_mean_mm", "posedep_anchored_mean_mm"):
        assert np.isfinite(rep["cape"][key]), key
    assert rep["pca"]["ae_mean_mm"] > 0 and rep["rigid"]["posedep_mean_mm"] > 0 and rep["test_frames"] == 48
    # it measures the test phase (the tiny set's val phase has as many frames, and alike): the
    # rigid baseline (each sequence's middle frame reused for all) recomputed here on the test
    # frames, and on the val frames, which must differ
    from capenet.data.layout import read_dataset

    def rigid_mm(phase):
        d = read_dataset(str(data), phase)
        disp, seq = np.asarray(d.disp), np.asarray(d.seq)
        e = [np.linalg.norm(disp[seq == k] - disp[seq == k][(seq == k).sum() // 2], axis=-1).mean(1) for k in np.unique(seq)]
        return float(np.concatenate(e).mean() * 1000)

    test_mm, val_mm = rigid_mm("test"), rigid_mm("val")
    assert abs(rep["rigid"]["posedep_mean_mm"] - test_mm) < 1e-4 * test_mm, (rep["rigid"], test_mm)
    assert abs(val_mm - test_mm) > 1e-2 * test_mm, (val_mm, test_mm)
    assert 0 <= rep["samples"]["inside_fraction"] <= 1
    assert {"cape_below_pca", "cape_below_rigid", "cape_anchored_below_rigid", "cape_15pct_below_pca_on_clothing",
            "label_adherence_97pct", "inside_raw_at_most_1pct"} <= set(rep["checks"])
    assert rep["splits"]["train"] == {"frames": 8 * 24, "sequences": 8} and rep["splits"]["val"]["frames"] == 48
    assert rep["clothing_vertices"] > 0 and np.isfinite(rep["cape"]["ae_clothing_mm"]) and np.isfinite(rep["pca"]["ae_clothing_mm"])
    la = rep["label_adherence"]
    assert la["model"]["samples"] == 4 * la["seeds"] and 0 <= la["model"]["overall"] <= 1 and la["ground_truth"]["samples"] == 48
    assert 0 <= rep["samples"]["inside_raw_fraction"] <= 1
    lad = rep["pca_by_latent"]  # the ladder's rung at the model's latent size is the PCA row itself
    assert lad["latent"][0] == 6 and abs(lad["ae_clothing_mm"][0] - rep["pca"]["ae_clothing_mm"]) < 1e-4 * rep["pca"]["ae_clothing_mm"]
    by = rep["posedep_garment_by_offset_mm"]
    assert by["offset_frames"][0] == 0 and by["rigid"][0] == 0.0 and by["rigid"][-1] > 0  # the copy is exact where it was taken
    assert len(by["cape"]) == len(by["offset_frames"]) > 10 and all(np.isfinite(by["cape"]))
    from capenet.evaluate_report import main as report_main, plot_posedep, write_doc

    plot_posedep(rep, str(tmp_path / "posedep.png"))
    assert (tmp_path / "posedep.png").stat().st_size > 1000
    doc = tmp_path / "evaluation.md"
    write_doc(dict(rep, latent_size=6), str(doc), str(tmp_path / "posedep.png"))
    assert "| **CAPE** |" in doc.read_text() and "below PCA's: **" in doc.read_text()
    assert "![pose dependence](posedep.png)" in doc.read_text()
    # the page again from the report's JSON alone (what `python -m capenet.evaluate_report` does):
    # the same block, posedep.png drawn beside it under images/
    (tmp_path / "report.json").write_text(json.dumps(dict(rep, latent_size=6), indent=2, sort_keys=True))
    again = tmp_path / "again" / "evaluation.md"
    again.parent.mkdir()
    assert report_main(["--report", str(tmp_path / "report.json"), "--doc", str(again)]) == 0
    assert (tmp_path / "again" / "images" / "posedep.png").is_file()
    assert again.read_text().replace("images/posedep.png", "posedep.png") == doc.read_text()
    from capenet.evaluate import record_in_bundle

    record_in_bundle(str(out), rep)
    ev = load_bundle(out).manifest["metrics"]["eval"]
    assert ev["cape"]["ae_mean_mm"] == rep["cape"]["ae_mean_mm"] and ev["test_frames"] == 48


def test_one_command_trains_on_a_cape_release(tmp_path):
    """`make train DATA=<CAPE release> SMPL_MODEL=...`: the release is converted with the user's
    SMPL model (here a synthetic stand-in in CAPE's layout) and an SMPL-topology model trains."""
    import tests.fixtures_cape as fx
    from capenet.train import main

    truth = fx.write_raw_release(str(tmp_path / "release"))
    np.savez(tmp_path / "SMPL_FAKE.npz", **fx.fake_smpl_model(truth["verts"], truth["faces"]))
    fx.write_obj(str(tmp_path / "template.obj"), truth["verts"], truth["faces"])
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.replace("epochs = 3", "epochs = 1").replace("batch_size = 8", "batch_size = 4"))
    main(["--config", str(cfg), "--data", str(tmp_path / "release"), "--run", str(tmp_path / "run"),
          "--smpl-model", str(tmp_path / "SMPL_FAKE.npz"), "--faces", str(tmp_path / "template.obj"),
          "--cape-out", str(tmp_path / "converted")])
    assert (tmp_path / "run" / "best.pt").is_file()
    body = Body.load(tmp_path / "converted" / "release" / "body.npz")
    assert body.n_vertices == len(truth["verts"]) and np.allclose(body.smpl_to_body, np.eye(3))


def test_not_a_dataset_gives_a_clear_message(tmp_path):
    from capenet.train import main

    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="not a packed dataset; if it is a CAPE release, also give --smpl-model"):
        main(["--data", str(tmp_path / "empty"), "--run", str(tmp_path / "r")])
    with pytest.raises(SystemExit, match="no such folder"):
        main(["--data", str(tmp_path / "nope"), "--run", str(tmp_path / "r")])


def test_coma_baseline_trains_without_conditions(tiny_data, tmp_path):
    from capenet.checkpoint import load_checkpoint
    from capenet.mesh import build_hierarchy
    from capenet.nn.model import MeshAutoencoder

    data, cfg = tiny_data
    own = tmp_path / "coma.toml"  # the CAPE config as its base, with a fold loss
    own.write_text(f'base = "{cfg}"\n[loss]\nfold = 3.0\n')
    run_train(data, own, tmp_path / "coma", "--model", "coma", "--epochs", "2")
    rows = [json.loads(l) for l in open(tmp_path / "coma" / "metrics.jsonl")]
    assert "gan_g" not in rows[0] and "fold" not in rows[0] and rows[-1]["kind"] == "val"
    body = Body.load(data / "body.npz")
    model, _ = load_checkpoint(str(tmp_path / "coma" / "best.pt"), build_hierarchy(body.vertices, body.faces))
    assert isinstance(model, MeshAutoencoder) and model.decoder.cond is None


def test_init_weights_of_another_mesh_are_refused(tiny_data, tmp_path):
    """optim.init_weights trained on another body mesh (the shipped weights, 13,718 vertices, for
    the tiny 600-vertex set) stop the run with a message naming the way out, before a step, where
    the mesh convolutions would otherwise load onto other vertices (their shapes agree)."""
    data, cfg = tiny_data
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    own = tmp_path / "from_shipped.toml"
    own.write_text(cfg.read_text().replace("[optim]", '[optim]\ninit_weights = "models/weights/cape-anny-v3.npz"'))
    assert os.path.isfile(os.path.join(root, "models", "weights", "cape-anny-v3.npz"))
    with pytest.raises(SystemExit, match="trained on another mesh.*configs/scratch.toml"):
        run_train(data, own, tmp_path / "run")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_config_base_file_is_merged_table_by_table(tmp_path):
    """``base = "x.toml"``: the base file's tables with the keys the file gives replaced; a cycle
    is refused; configs/scratch.toml is the default configuration trained from scratch."""
    from capenet.config import load_config

    (tmp_path / "a.toml").write_text('[loss]\nkl = 0.5\nedge = 2.0\n[optim]\nlr = 0.1\nepochs = 7\n')
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.toml").write_text('base = "../a.toml"\n[optim]\nlr = 0.2\n')
    c = load_config(str(tmp_path / "sub" / "b.toml"))
    assert (c.optim.lr, c.optim.epochs, c.loss.kl, c.loss.edge) == (0.2, 7, 0.5, 2.0)
    (tmp_path / "a.toml").write_text('base = "sub/b.toml"\n')
    with pytest.raises(ValueError, match="cycle"):
        load_config(str(tmp_path / "a.toml"))
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    coma, default = load_config(os.path.join(root, "scratch.toml")), load_config(os.path.join(root, "default.toml"))
    assert coma.network == default.network and coma.loss == default.loss
    assert default.optim.init_weights and not coma.optim.init_weights and coma.optim.lr > default.optim.lr


def test_learning_rate_schedule():
    """The paper's warm-up then decay (code defaults), an annealing phase (v2's and v3's
    schedules: the last epoch at final_lr), and the shipped config's rate from its first step."""
    from capenet.config import OptimConfig, load_config

    o = OptimConfig()
    assert o.lr_at(0) == pytest.approx(2e-3) and o.lr_at(4) == pytest.approx(1e-2)
    assert o.lr_at(5.5) == pytest.approx(1e-2 * 0.99) and o.final_epochs == 0
    a = OptimConfig(lr=5e-4, warmup_epochs=0, decay=0.8, epochs=4, final_epochs=1.0, final_lr=1e-4)
    assert [a.lr_at(e) for e in (0, 1.5, 2.9)] == pytest.approx([5e-4, 4e-4, 5e-4 * 0.64])
    assert a.lr_at(3) == a.lr_at(3.99) == pytest.approx(1e-4)
    d = load_config(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "default.toml")).optim
    assert d.lr_at(0) == pytest.approx(d.lr) and d.lr_at(d.epochs - 0.01) == pytest.approx(d.lr * d.decay ** int(d.epochs - 0.01))


def test_encode_other_frame_pairs_frames_of_one_sequence(tiny_data, tmp_path, monkeypatch):
    """With ``encode_other_frame`` the encoder's input is another frame of the same sequence
    (never a frame of another sequence, never the frame itself where the sequence has more),
    drawn with the given probability, and aligned with the batch's sorted frames."""
    import torch

    from capenet.train import Split

    data, _ = tiny_data
    split = Split(str(data), "train")
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(split))[:64]
    other = split.same_sequence(idx, rng)
    assert (split.seq[other] == split.seq[idx]).all() and (other != idx).all()
    assert len(set(other.tolist())) > 40  # spread over the sequence, not one fixed partner
    x, pose, outfit, x_enc = split.batch(idx, "cpu", other=(1.0, np.random.default_rng(1)))
    disp = np.asarray(split.disp)
    rows = np.sort(idx)
    assert torch.equal(x, torch.from_numpy(disp[rows]))
    enc = x_enc.numpy()
    for i, f in enumerate(rows):  # each row encodes some other frame of its own sequence
        same = np.flatnonzero(split.seq == split.seq[f])
        hits = [g for g in same if np.array_equal(disp[g], enc[i])]
        assert hits and f not in hits
    *_, x_same = split.batch(idx, "cpu", other=(0.0, np.random.default_rng(1)))
    assert torch.equal(x_same, x)
    # the training loop hands the pairs to the step when the config asks for them
    import capenet.train as train_mod

    seen = []
    real_step = train_mod.train_step
    monkeypatch.setattr(train_mod, "train_step", lambda gen, disc, batch, *a, **k: seen.append(len(batch)) or real_step(gen, disc, batch, *a, **k))
    cfg = tmp_path / "other.toml"
    cfg.write_text(TINY + "encode_other_frame = 0.5\n")
    run_train(data, cfg, tmp_path / "run", "--max-steps", "3")
    assert seen == [4, 4, 4]


def test_generator_losses_encode_the_given_frame(tiny_data):
    """``x_enc`` feeds the encoder only: the reconstruction is compared with ``x`` in both cases,
    and encoding a different frame changes the code and so the loss."""
    import torch

    from capenet.config import load_config
    from capenet.losses import mesh_edges
    from capenet.mesh import build_hierarchy
    from capenet.nn.model import CAPE
    from capenet.distributed import _Gen
    from capenet.train import Split, dataset_body
    from capenet.training import generator_losses

    data, cfg_path = tiny_data
    cfg = load_config(str(cfg_path))
    body = dataset_body(str(data))
    torch.manual_seed(0)
    model = CAPE(build_hierarchy(body.vertices, body.faces), cfg.network).eval()
    gen = _Gen(model)
    split = Split(str(data), "train")
    x, pose, outfit, x_enc = split.batch(np.arange(0, 160, 20), "cpu", other=(1.0, np.random.default_rng(0)))
    edges = torch.as_tensor(mesh_edges(body.faces))
    calls = []
    hook = model.encoder.register_forward_hook(lambda m, inp, out: calls.append(inp[0]))
    torch.manual_seed(1)
    _, p_same, _, _ = generator_losses(gen, None, x, pose, outfit, edges, cfg.loss)
    torch.manual_seed(1)
    _, p_other, rec, _ = generator_losses(gen, None, x, pose, outfit, edges, cfg.loss, x_enc=x_enc)
    hook.remove()
    assert torch.equal(calls[0], x) and torch.equal(calls[1], x_enc)
    assert rec.shape == x.shape and p_same["recon"] != p_other["recon"]


def test_encode_other_frame_outside_0_1_is_refused(tiny_data, tmp_path):
    """A probability outside [0, 1] stops the run with a message naming the key, before any
    run folder is written."""
    from capenet.config import config_from_dict

    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match=r"encode_other_frame is a probability in \[0, 1\], got " + str(bad)):
            config_from_dict({"optim": {"encode_other_frame": bad}})
    data, _ = tiny_data
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TINY + "encode_other_frame = 2.0\n")
    with pytest.raises(ValueError, match="encode_other_frame"):
        run_train(data, cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def _copy_phases(src, dst, phases):
    import shutil

    dst.mkdir()
    for f in os.listdir(src):
        if f.split("_")[0] in phases or not f.endswith(".npy"):
            shutil.copy(src / f, dst / f)


def test_validation_uses_the_val_phase_and_never_the_test_split(tiny_data, tmp_path):
    """best.pt is chosen on the val phase: training runs with the test arrays gone, validates on
    the val phase's frames, and records the rule in the checkpoint."""
    import torch

    data, cfg = tiny_data
    no_test = tmp_path / "no_test"
    _copy_phases(data, no_test, ("train", "val"))
    run_train(no_test, cfg, tmp_path / "run", "--epochs", "1")
    val = [json.loads(l) for l in open(tmp_path / "run" / "metrics.jsonl") if '"val"' in l]
    assert val[-1]["frames"] == 2 * 24 and "ae_clothing_mm" in val[-1]
    prov = torch.load(tmp_path / "run" / "best.pt", weights_only=False)["meta"]["provenance"]["data"]
    assert prov["validation"] == "the dataset's val phase" and prov["val_frames"] == 48 and prov["train_frames"] == 8 * 24


def test_without_a_val_phase_the_last_training_frames_are_held_out(tiny_data, tmp_path):
    """The official CAPE rule (the last training frames), for data with no val phase: those
    frames are validated on and not trained on."""
    import torch

    from capenet.train import training_splits

    data, cfg = tiny_data
    no_val = tmp_path / "no_val"
    _copy_phases(data, no_val, ("train", "test"))
    train, val, rule = training_splits(str(no_val))
    n = 8 * 24
    k = min(100, n // 5)
    assert len(train) == n - k and len(val) == k and "last" in rule
    assert np.array_equal(val.disp[np.arange(k)], np.load(no_val / "train_disp.npy")[n - k:])
    assert np.array_equal(np.asarray(train.disp[np.arange(n - k)]), np.load(no_val / "train_disp.npy")[:n - k])
    run_train(no_val, cfg, tmp_path / "run", "--epochs", "1")
    prov = torch.load(tmp_path / "run" / "best.pt", weights_only=False)["meta"]["provenance"]["data"]
    assert prov["train_frames"] == n - k and prov["val_frames"] == k


def test_outfit_mask_is_learned_from_the_data_and_exported(tiny_data, tmp_path):
    """output_mask = "outfit": each outfit type moves only the vertices its training garments
    cover; the mask is set from the training split, kept in the checkpoint and in the ONNX
    decoder (exact zeros elsewhere)."""
    import torch

    from capenet.checkpoint import load_checkpoint
    from capenet.data.layout import read_dataset
    from capenet.mesh import build_hierarchy

    data, cfg = tiny_data
    masked = tmp_path / "masked"
    _copy_phases(data, masked, ("train", "val", "test"))
    body = Body.load(masked / "body.npz")
    z = body.vertices[:, 2]
    for ph in ("train", "val", "test"):
        d = read_dataset(str(masked), ph)
        label = np.asarray(d.clo_label).argmax(1)
        keep = z[None, :] > np.quantile(z, 0.2 + 0.15 * label)[:, None]  # outfit k covers less the larger k
        np.save(masked / f"{ph}_disp.npy", (np.asarray(d.disp) * keep[..., None]).astype(np.float32))
    cfg2 = tmp_path / "masked.toml"
    cfg2.write_text(TINY.replace("[network]", '[network]\noutput_mask = "outfit"'))
    run_train(masked, cfg2, tmp_path / "run", "--epochs", "1")
    model, _ = load_checkpoint(str(tmp_path / "run" / "best.pt"), build_hierarchy(body.vertices, body.faces))
    d = read_dataset(str(masked), "train")
    label = np.asarray(d.clo_label).argmax(1)
    for k in range(4):
        want = (np.abs(np.asarray(d.disp)[label == k]).max(axis=(0, 2)) > 1e-4)
        np.testing.assert_array_equal(model.decoder.out_mask[k].numpy() > 0, want)
    assert (model.decoder.out_mask.sum(1).numpy() > 0).all() and model.decoder.out_mask[3].sum() < model.decoder.out_mask[0].sum()
    from capenet.export import main as export_main
    from cape_addon.core.runtime import Decoder, outfit_one_hot, sample_z

    export_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--body", str(masked / "body.npz"), "--out", str(tmp_path / "b"), "--name", "m"])
    b = load_bundle(tmp_path / "b")
    dec = Decoder(b)
    Z = np.stack([sample_z(s, b.latent_size) for s in range(3)])
    pose = np.tile(np.eye(3).ravel(), (3, 14)).astype(np.float32)
    for k, name in enumerate(b.outfits):
        S = dec.decode(Z, pose, outfit_one_hot(b, name, 3))
        off = model.decoder.out_mask[k].numpy() == 0
        assert np.all(S[:, off] == 0) and np.abs(S[:, ~off]).max() > 0, name
        with torch.no_grad():
            ref = model.decoder(torch.from_numpy(Z), torch.from_numpy(pose), torch.from_numpy(outfit_one_hot(b, name, 3)))
        np.testing.assert_allclose(S, ref.numpy(), atol=1e-5)


def test_kept_weights_re_export_the_same_bundle(tiny_data, tmp_path):
    """`make bundle` keeps the network weights (npz, no pickle, with the mesh hierarchy) so a
    later export needs no checkpoint: the bundle re-exported from them decodes and encodes as the
    one exported from the checkpoint."""
    from capenet.export import main as export_main
    from cape_addon.core.runtime import Decoder, encode, sample_z

    data, cfg = tiny_data
    run_train(data, cfg, tmp_path / "run", "--epochs", "1")
    w = tmp_path / "weights" / "tiny.npz"
    export_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--body", str(data / "body.npz"),
                 "--out", str(tmp_path / "a"), "--name", "tiny", "--save-weights", str(w)])
    with np.load(w, allow_pickle=False) as z:
        assert not any(k.startswith("param/discriminator") for k in z.files) and "hierarchy/n_levels" in z.files
    export_main(["--weights", str(w), "--body", str(data / "body.npz"), "--out", str(tmp_path / "b"), "--name", "tiny"])
    a, b = load_bundle(tmp_path / "a"), load_bundle(tmp_path / "b")
    assert a.manifest["provenance"]["training"] == b.manifest["provenance"]["training"]
    Z = np.stack([sample_z(s, a.latent_size) for s in range(4)])
    pose = np.random.default_rng(0).normal(size=(4, 126)).astype(np.float32)
    oh = np.eye(4, dtype=np.float32)
    np.testing.assert_array_equal(Decoder(a).decode(Z, pose, oh), Decoder(b).decode(Z, pose, oh))
    x = np.asarray(np.load(data / "test_disp.npy")[:3])
    np.testing.assert_array_equal(encode(a, x)[0], encode(b, x)[0])
    with pytest.raises(SystemExit, match="vertices"):
        export_main(["--weights", str(w), "--out", str(tmp_path / "c")])  # the default body has 13,718


def test_resume_is_exact(tiny_data, tmp_path):
    """N steps, stop, resume, M more give the same weights and optimiser state as N + M steps
    without a stop (same seed): model, optimisers and RNG state all come back."""
    import torch

    data, cfg = tiny_data
    cfg2 = tmp_path / "c.toml"
    cfg2.write_text(TINY.replace("[optim]", "[optim]\nencode_other_frame = 0.5"))  # its RNG too
    run_train(data, cfg2, tmp_path / "a", "--max-steps", "7")
    # rows a killed run logged after its last checkpoint are forgotten on resume, not doubled
    with open(tmp_path / "a" / "metrics.jsonl", "a") as fh:
        for step in (8, 10):
            fh.write(json.dumps({"kind": "train", "epoch": step / 24, "step": step, "recon": 1.0}) + "\n")
    run_train(data, cfg2, tmp_path / "a", "--resume", "--max-steps", "30")
    run_train(data, cfg2, tmp_path / "b", "--max-steps", "30")
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert a["progress"]["global_step"] == b["progress"]["global_step"] == 30
    for k in b["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for key in ("opt_g", "opt_d", "opt_c"):
        sa, sb = a[key]["state"], b[key]["state"]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sb), key
    assert torch.equal(a["rng"], b["rng"])
    steps = [[r["step"] for r in map(json.loads, open(tmp_path / run / "metrics.jsonl")) if r["kind"] == "train"] for run in "ab"]
    assert steps[0] == steps[1] == list(range(2, 31, 2))


def test_training_learns_and_export_carries_the_weights(tiny_data, tmp_path):
    """On the tiny set a short run brings the validation error far below the untrained one and
    below predicting no clothing at all (CAPE and the CoMA-style baseline), under any thread
    count; the exported decoder is the trained network, not a fresh one."""
    import torch

    from capenet.checkpoint import load_checkpoint
    from capenet.export import main as export_main
    from capenet.mesh import build_hierarchy
    from capenet.nn.model import CAPE
    from capenet.config import load_config
    from capenet.train import Split, validate
    from cape_addon.core.runtime import Decoder, sample_z

    data, _ = tiny_data
    # the shipped config's scales (decoder in cm, encoder sees cm): without them the tiny run
    # ended near the error of predicting zeros, above or below it with the thread count
    cfg = tmp_path / "scaled.toml"
    cfg.write_text(TINY.replace("[network]", "[network]\ndec_output_scale = 0.01\nenc_input_scale = 100.0"))
    body = Body.load(data / "body.npz")
    hier = build_hierarchy(body.vertices, body.faces)
    val = Split(str(data), "val")
    torch.manual_seed(0)
    fresh = CAPE(hier, load_config(str(cfg)).network)
    untrained = validate(fresh, val, "cpu")["ae_mean_mm"]
    nothing = float(np.linalg.norm(np.asarray(val.disp), axis=-1).mean() * 1000)  # the error of predicting zeros
    for kind in ("cape", "coma"):
        run_train(data, cfg, tmp_path / kind, "--model", kind, "--epochs", "3")
        model, _ = load_checkpoint(str(tmp_path / kind / "best.pt"), hier)
        trained = validate(model, val, "cpu")["ae_mean_mm"]
        assert trained < 0.7 * min(untrained, nothing), (kind, trained, untrained, nothing)
    model, _ = load_checkpoint(str(tmp_path / "cape" / "best.pt"), hier)
    export_main(["--checkpoint", str(tmp_path / "cape" / "best.pt"), "--body", str(data / "body.npz"), "--out",
                 str(tmp_path / "bundle"), "--name", "tiny"])
    b = load_bundle(tmp_path / "bundle")
    Z = np.stack([sample_z(s, b.latent_size) for s in range(3)])
    pose = np.random.default_rng(1).normal(scale=0.3, size=(3, 126)).astype(np.float32)
    oh = np.eye(4, dtype=np.float32)[[0, 1, 3]]
    got = Decoder(b).decode(Z, pose, oh)
    with torch.no_grad():
        want = model.decoder(torch.from_numpy(Z), torch.from_numpy(pose), torch.from_numpy(oh)).numpy()
        other = fresh.decoder(torch.from_numpy(Z), torch.from_numpy(pose), torch.from_numpy(oh)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.abs(got - other).max() > 100 * np.abs(got - want).max()


def test_validation_measures_the_clothing_vertices_the_dataset_names(tiny_data, tmp_path):
    """A dataset that names its clothing vertices (the official CAPE set, kept by the reader) is
    validated on them; the decoder's output mask still comes from what the garments cover."""
    import shutil

    import torch

    data, cfg = tiny_data
    named = tmp_path / "named"
    shutil.copytree(data, named)
    np.save(named / "clothing_vertices.npy", np.arange(0, 600, 7, dtype=np.int32))
    meta = json.loads((named / "meta.json").read_text())
    meta["clothing_vertices"] = {"file": "clothing_vertices.npy", "count": len(range(0, 600, 7))}
    (named / "meta.json").write_text(json.dumps(meta))
    for folder, run, want in ((data, tmp_path / "a", None), (named, tmp_path / "b", len(range(0, 600, 7)))):
        run_train(folder, cfg, run, "--max-steps", "2")
        st = torch.load(run / "last.pt", weights_only=False)
        got = st["meta"]["provenance"]["data"]["clothing_vertices"]
        assert got == want if want else got > 100, got
        if want:
            assert st["model"]["decoder.out_mask"].sum(0).gt(0).sum() != want  # the mask is the garments' cover


def test_a_motion_model_learns_what_the_pose_cannot_explain(body, tmp_path):
    """Clothing that lags the body's travel (displacements proportional to the root's velocity,
    which the pose does not tell) is learned by a motion model's dynamic part: at Dynamics 1 its
    validation error is well below its own pose-only part's (Dynamics 0), and the exported bundle
    gives the same offsets from the same frames through condition_sequence."""
    import torch

    from capenet.checkpoint import load_checkpoint
    from capenet.export import main as export_main
    from capenet.mesh import build_hierarchy
    from capenet.config import load_config
    from capenet.train import Split
    from cape_addon.core.conditioning import condition_sequence
    from cape_addon.core.runtime import Decoder

    small = small_body(body)
    V = small.vertices
    rng = np.random.default_rng(3)
    lag = np.stack([np.sin(3 * V[:, 1]), np.cos(2 * V[:, 2]), 0.5 * np.sin(5 * V[:, 0])], 1)  # (V, 3) the lag's shape

    def seq(k, T=30, speed=1.0):
        """Sequence k (its motion drawn from its own stream); at ``speed`` ≠ 1 a replay of it
        (frame i shows its motion at frame i·speed: the same poses, the velocity × speed)."""
        r = np.random.default_rng([3, k])
        f, ph, A, fv, pv = r.uniform(0.5, 1.5), r.uniform(0, 6, 3), r.uniform(-1.5, 1.5), r.uniform(0.3, 1.0), r.uniform(0, 6)
        t = np.arange(T) / 30.0 * speed  # the motion's own time
        pose = np.zeros((T, 72))
        pose[:, 3 * 18:3 * 18 + 3] = 0.4 * np.sin(2 * np.pi * f * t[:, None] + ph)
        trans = np.zeros((T, 3))
        trans[:, 0] = np.cumsum(A * np.sin(2 * np.pi * fv * t + pv)) * speed / 30.0  # A sin(...) m/s along x, at speed 1
        v = np.gradient(trans[:, 0]) * 30.0  # m/s
        disp = np.stack([0.006 * np.sin(4 * V[:, [2, 0, 1]] + pose[i, 54:57].sum()) + 0.01 * v[i] * lag for i in range(T)])
        info = {} if speed == 1.0 else {"speed": speed, "replay_of": f"m{k}"}
        return Sequence(f"m{k}" + ("" if speed == 1.0 else f"x{speed:g}"), pose, small.smpl_pose_to_rotmats(pose),
                        disp.astype(np.float32), k % 4, info, trans=trans)

    data = tmp_path / "data"
    data.mkdir()
    # the last test sequence repeats sequence m16 (its motion) with its cloth moved by 1 mm at every
    # vertex, the same way on every frame: as a prediction of m16 it is 1 mm off, anchored 0
    shift = rng.normal(size=(len(V), 3))
    shift *= 0.001 / np.linalg.norm(shift, axis=1, keepdims=True)
    m16 = seq(16)
    repeat = Sequence("m16_repeat", m16.pose, m16.rot, (m16.disp + shift).astype(np.float32), m16.outfit,
                      {"repeat_of": "m16"}, trans=m16.trans)
    write_tiny(data, small, {"train": [seq(k) for k in range(12)], "val": [seq(k) for k in range(12, 15)],
                             "test": [seq(k) for k in range(15, 19)] + [seq(15, speed=2.0), repeat]})
    cfg = tmp_path / "motion.toml"
    # the encoder sees another frame of the sequence: the code cannot carry this frame's lag; the
    # decoder works in centimetres as the shipped config's (an untrained one starts near zero)
    cfg.write_text(TINY.replace("[network]", "[network]\nmotion_window_s = 0.2\nmotion_rate = 15.0\ndyn_hidden = 32\n"
                                "dyn_basis = 8\ndec_output_scale = 0.01\nenc_input_scale = 100.0")
                   .replace("epochs = 3", "epochs = 6") + "static_share = 0.25\nencode_other_frame = 1.0\n[loss]\ngan = 0.0\n")
    run_train(data, cfg, tmp_path / "run")
    hier = build_hierarchy(small.vertices, small.faces)
    model, _ = load_checkpoint(str(tmp_path / "run" / "best.pt"), hier)
    spec = load_config(str(cfg)).network.motion_spec()
    val = Split(str(data), "val")
    val.add_motion(spec)
    x, pose, outfit = val.batch(np.arange(len(val)), "cpu")
    with torch.no_grad():
        mu, _ = model.encoder(x)
        err = {}
        for a in (0.0, 1.0):
            pose[:, -1] = a
            err[a] = float((model.decoder(mu, pose, outfit) - x).norm(dim=-1).mean()) * 1000
    assert err[1.0] < 0.6 * err[0.0], err
    # the exported bundle, fed through condition_sequence, is the trained network
    export_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--body", str(data / "body.npz"), "--out",
                 str(tmp_path / "bundle"), "--name", "tiny-motion"])
    b = load_bundle(tmp_path / "bundle")
    assert b.motion == spec
    d = read_dataset(str(data), "val")
    rows = np.flatnonzero(d.seq == 0)
    inp = condition_sequence(b, d.rot[rows].reshape(-1, 24, 3, 3), d.trans[rows], 30.0)
    np.testing.assert_allclose(inp["motion"], val.pose[rows, 126:-1], atol=1e-6)
    got = Decoder(b).decode(mu[rows].numpy(), inp["pose"], outfit[rows].numpy(), motion=inp["motion"], dynamics=1.0)
    pose[:, -1] = 1.0
    with torch.no_grad():
        want = model.decoder(mu[rows], pose[rows], outfit[rows]).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    # make eval measures the motion model with each frame's window, and its pose-only part apart
    from capenet.evaluate import evaluate

    rep = evaluate(str(tmp_path / "bundle"), str(data), coma_ckpt=None, n_samples=4, log=lambda s: None)
    # the repeat is measured against its sequence alone and kept out of every other measure
    assert rep["test_frames"] == 5 * 30 and rep["posedep_sequences"] == 5
    nf = rep["noise_floor"]
    assert (nf["sequences"], nf["of_sequences"]) == (1, 5)
    assert rep["splits"]["test"] == {"frames": 150, "sequences": 5, "repeats": {"sequences": 1, "frames": 30}}
    assert nf["garment_mm"]["simulator_repeat"] == pytest.approx(1.0, abs=1e-3), nf
    assert nf["garment_mm"]["simulator_repeat_anchored"] < 1e-3, nf
    assert set(nf["by_offset_mm"]) >= {"offset_frames", "rigid", "cape", "simulator_repeat"}
    assert len(nf["by_offset_mm"]["simulator_repeat"]) == len(nf["by_offset_mm"]["offset_frames"]) > 10
    from capenet.evaluate_report import plot_posedep, results_block

    page = results_block(dict(rep, latent_size=6), str(tmp_path / "evaluation.md"), mesh_pictures=False)
    assert "| the simulator run again | 1.00 |" in page and "| the simulator run again, anchored | 0.00 |" in page, page
    plot_posedep(rep, str(tmp_path / "posedep.png"))
    assert (tmp_path / "posedep.png").stat().st_size > 1000
    assert rep["cape"]["ae_mean_mm"] < 0.8 * rep["dynamics_zero"]["ae_mean_mm"], (rep["cape"], rep["dynamics_zero"])
    assert rep["cape"]["posedep_garment_mm"] < rep["dynamics_zero"]["posedep_garment_mm"]
    by = rep["posedep_garment_by_offset_mm"]
    assert len(by["dynamics_zero"]) == len(by["cape"]) == len(by["offset_frames"])
    assert set(rep["folds"]) >= {"simulator", "reconstruction", "samples"} and rep["folds"]["simulator"] > 0
    assert all(0 <= rep["folded_over"][k] <= 1 for k in ("simulator", "reconstruction", "samples"))
    assert all(0 <= rep["past_middle"][k] <= 1 for k in ("simulator", "reconstruction", "samples"))
    assert "folded over" in page.lower() and "past the middle of a gap" in page.lower(), page
    assert rep["style"]["data_sd_mm"] > 0 and rep["style"]["samples_sd_mm"] >= 0
    # the speed replay: the same poses at twice the speed differ by the doubled lag alone; the
    # pose-only part decodes them alike, the motion model explains a good part of the difference (36 % here, at
    # twice the largest training velocity)
    sp = rep["speed_pairs"]
    assert sp["replays"] == 1 and sp["pairs"] == 15 and sp["simulator_mm"] > 0.5, sp
    assert abs(sp["dynamics_zero_error_mm"] - sp["simulator_mm"]) < 0.01 * sp["simulator_mm"], sp
    assert sp["explained"] > 0.2 and sp["by_speed"]["2"]["cape_error"] == pytest.approx(sp["cape_error_mm"]), sp
    # and that difference is a function of the motion: the vertices' own kinematics predict it
    assert sp["kinematic_r2"] > 0.5, sp
    # stage two (capenet.dynfit): the head alone, from zero, fitted to the frozen pose-only
    # network's residuals finds the lag again; the rest of the network is bit for bit unchanged
    from capenet.dynfit import main as dynfit_main

    out = tmp_path / "run" / "dynfit.pt"
    assert dynfit_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--data", str(data), "--out", str(out),
                        "--epochs", "60", "--patience", "10", "--lr", "3e-3", "--threads", "1"]) == 0
    rep2 = json.loads(out.with_suffix(".json").read_text())
    assert rep2["best"]["val_mm"] < 0.6 * rep2["val_pose_only_mm"], rep2["best"]
    a, b2 = torch.load(tmp_path / "run" / "best.pt", weights_only=False)["model"], torch.load(out, weights_only=False)["model"]
    changed = {k for k in a if not torch.equal(a[k], b2[k])}
    assert changed and all(k.startswith("decoder.dynamic.") for k in changed), changed
    fitted, _ = load_checkpoint(str(out), hier)  # the written head, on the decoder's own inputs
    mid = np.concatenate([np.full((val.seq == k).sum(), np.flatnonzero(val.seq == k)[(val.seq == k).sum() // 2])
                          for k in np.unique(val.seq)])  # each sequence's middle frame's code, as dynfit validates
    with torch.no_grad():
        z = fitted.encoder(x)[0][mid]
        e = {}
        for a_ in (0.0, 1.0):
            pose[:, -1] = a_
            e[a_] = float((fitted.decoder(z, pose, outfit) - x).norm(dim=-1).mean()) * 1000
    assert e[1.0] < 0.6 * e[0.0], e
    # with the inertia term the head trades fit for a clothing that accelerates less in the world:
    # measured on the validation frames for both heads, the same way, it is well below the fit's
    from capenet.data.splits import dataset_body
    from capenet.dynfit import inertia_mean, inertia_set

    out_i = tmp_path / "run" / "dynfit_i.pt"
    assert dynfit_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--data", str(data), "--out", str(out_i),
                        "--epochs", "20", "--patience", "5", "--lr", "3e-3", "--threads", "1", "--inertia", "10", "--spring", "0"]) == 0
    rep3 = json.loads(out_i.with_suffix(".json").read_text())
    # again: the inertia sets come from their cache beside the output, and the fit is the same
    assert (tmp_path / "run" / "dynfit_inertia.npz").is_file()
    assert dynfit_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--data", str(data), "--out", str(out_i),
                        "--epochs", "20", "--patience", "5", "--lr", "3e-3", "--threads", "1", "--inertia", "10", "--spring", "0"]) == 0
    assert json.loads(out_i.with_suffix(".json").read_text())["best"] == rep3["best"]
    assert rep3["inertia"] == 10.0 and rep3["spring_hz"] == 0.0 and "val_objective" in rep3["best"], rep3["best"]
    body_ = dataset_body(str(data))
    acc = {}
    for name, path in (("fit", out), ("inertia", out_i)):
        m, _ = load_checkpoint(str(path), hier)
        acc[name] = inertia_mean(m.decoder.dynamic, inertia_set(m.eval(), val, body_, np.ones(len(V), bool), log=lambda s: None))
    assert acc["inertia"] < 0.9 * acc["fit"], acc
    # with the fold term (the term itself: test_the_fold_term_...; what it does to a fit:
    # test_the_fold_term_brings_back_...) the fit reports its fold scores, and it starts from the
    # network's kept weights (models/weights' npz) as well as from a checkpoint: the same fit
    from capenet.checkpoint import load_state, save_weights

    kept = tmp_path / "kept.npz"
    save_weights(str(kept), model, hier, load_state(str(tmp_path / "run" / "best.pt"))["config"], {})
    out_f, out_k = tmp_path / "run" / "dynfit_f.pt", tmp_path / "kept" / "dynfit_f.pt"
    for src, dst in ((tmp_path / "run" / "best.pt", out_f), (kept, out_k)):
        assert dynfit_main(["--checkpoint", str(src), "--data", str(data), "--out", str(dst), "--epochs", "10",
                            "--patience", "10", "--lr", "3e-3", "--threads", "1", "--fold", "30"]) == 0
    rep_f = json.loads(out_f.with_suffix(".json").read_text())
    assert json.loads(out_k.with_suffix(".json").read_text())["best"] == rep_f["best"]
    assert rep_f["fold"] == 30.0 and {"val_fold_mm", "val_folds", "val_objective"} <= set(rep_f["best"]), rep_f["best"]
    assert rep_f["best"]["val_objective"] == pytest.approx(rep_f["best"]["val_mm"] + 30 * rep_f["best"]["val_fold_mm"])
    # kept weights of a network for another body (the shipped one's 13,718 vertices) are refused
    # before anything is read or written
    shipped = os.path.join(os.path.dirname(__file__), "..", "models", "weights", "cape-anny-default.npz")
    with pytest.raises(SystemExit, match=r"a network for 13718 vertices, the data's body has"):
        dynfit_main(["--checkpoint", shipped, "--data", str(data), "--out", str(tmp_path / "other" / "dynfit.pt")])
    assert not (tmp_path / "other").exists()


def test_vertex_kinematics_are_the_past_motion_in_each_vertex_frame(body):
    """make eval's vertex kinematics: a body turned about the vertical and travelling at a
    constant velocity moves every vertex at that velocity seen in its own (turned) frame, without
    acceleration once under way; the first frame is at rest (the first pose held before it), and
    a frame reads no later frame."""
    from capenet.evaluate import KIN_TAUS, vertex_kinematics
    from cape_addon.core.rotations import axis_angle_to_matrix

    small = small_body(body)
    T, fps, v = 12, 30.0, np.array([0.6, 0.0, -0.3])
    rot = np.broadcast_to(np.eye(3), (T, 24, 3, 3)).copy()
    R = axis_angle_to_matrix(np.array([0.0, 0.7, 0.0]))
    rot[:, 0] = R
    trans = np.arange(T)[:, None] * v / fps
    verts = np.arange(0, small.n_vertices, 7)
    k = vertex_kinematics(small, rot, trans, fps, verts)
    n = len(KIN_TAUS)
    assert k.shape == (T, len(verts), 6 * n)
    vel, acc = k[..., :3], k[..., 3 * n:3 * n + 3]  # the unfiltered velocity and acceleration
    np.testing.assert_allclose(vel[1:], np.broadcast_to(R.T @ v, vel[1:].shape), atol=1e-5)
    np.testing.assert_allclose(acc[2:], 0.0, atol=1e-3)
    assert np.abs(k[0]).max() < 1e-6 and np.abs(acc[1]).max() > 1.0
    later = trans.copy()
    later[6:] += 0.2  # a jump at frame 6 changes nothing before it
    k2 = vertex_kinematics(small, rot, later, fps, verts)
    np.testing.assert_array_equal(k2[:6], k[:6])
    assert np.abs(k2[6] - k[6]).max() > 1.0


def test_repeats_that_are_not_last_or_not_their_sequences_motion_are_refused():
    """make eval reads the repeats after the split's own sequences, each with its sequence's
    frames and motion; a split packed otherwise stops with a message before any measure."""
    from types import SimpleNamespace

    from capenet.evaluate import repeat_rows

    rot = np.tile(np.eye(3, dtype=np.float32).reshape(1, 9), (9, 24))
    rot[:3] += np.linspace(0, 0.3, 3)[:, None]  # sequence 0's motion, repeated by sequence 2
    rot[6:] = rot[:3]
    meta = {"phases": {"test": {"sequences": ["a", "b", "a_repeat"], "info": [{}, {}, {"repeat_of": "a"}]}}}
    split = lambda seq, r=rot: SimpleNamespace(meta=meta, seq=np.array(seq), rot=r)  # noqa: E731
    rep, own = repeat_rows(split([0, 0, 0, 1, 1, 1, 2, 2, 2]))
    assert own == 6 and list(rep) == [0] and list(rep[0]) == [6, 7, 8]
    with pytest.raises(SystemExit, match="repeats are not its last sequences"):
        repeat_rows(split([0, 0, 0, 2, 2, 2, 1, 1, 1]))
    other = rot.copy()
    other[7] += 0.1
    with pytest.raises(SystemExit, match="repeat 2 does not play the motion of its sequence 0"):
        repeat_rows(split([0, 0, 0, 1, 1, 1, 2, 2, 2], other))
    with pytest.raises(SystemExit, match="repeat 2 does not play the motion of its sequence 0"):
        repeat_rows(split([0, 0, 0, 1, 1, 1, 1, 2, 2]))


def test_the_inertia_term_is_the_squared_world_acceleration_of_the_clothing():
    """dynfit's inertia term: per garment vertex, the squared second difference in time of its
    world position, the pose-only clothing's (given) plus the head's output (mm) turned by the
    vertex's skinning rotation and cut by the outfit's mask; a head that cancels the clothing's
    acceleration brings it to zero."""
    from types import SimpleNamespace

    import torch

    from capenet.dynfit import inertia_terms
    from cape_addon.core.rotations import axis_angle_to_matrix

    rng = np.random.default_rng(0)
    T, G, V = 4, 3, 5
    g = np.array([0, 2, 4])
    known = rng.normal(size=(T, G, 3)).astype(np.float32)
    R = axis_angle_to_matrix(rng.normal(size=(T * G, 3))).reshape(T, G, 3, 3).astype(np.float32)
    mask = np.ones((T, G), np.float32)
    mask[:, 1] = 0.0  # vertex 2 is off this outfit's mask
    H = rng.normal(size=(T, V, 3)).astype(np.float32)  # the head's output per frame (mm)
    # a "head" whose output is row t of H: inputs one-hot in the frame, basis H / 10
    head = SimpleNamespace(mlp=torch.nn.Identity(), basis=torch.from_numpy(H.reshape(T, -1) / 10.0))
    ins = {"X": np.eye(T, dtype=np.float32), "known": known, "R": R, "mask": mask, "g": g}
    got = inertia_terms(head, ins, np.array([2, 3])).numpy()
    x = known + np.einsum("tvij,tvj->tvi", R, H[:, g] * mask[..., None])
    want = ((x[2:] - 2 * x[1:-1] + x[:-2]) ** 2).sum(-1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    bare = inertia_terms(None, ins, np.array([2, 3])).numpy()
    np.testing.assert_allclose(bare, ((known[2:] - 2 * known[1:-1] + known[:-2]) ** 2).sum(-1), rtol=1e-5, atol=1e-5)
    # the head that undoes the clothing's motion (world positions held still) has none
    still = np.zeros_like(H)
    still[:, g] = np.einsum("tvji,tvj->tvi", R, known[0] - known)
    head.basis = torch.from_numpy(still.reshape(T, -1) / 10.0)
    ins["mask"] = np.ones_like(mask)
    assert inertia_terms(head, ins, np.array([2, 3])).abs().max() < 1e-8 + 1e-5


def test_the_fold_term_is_the_fold_loss_of_the_clothing_with_the_head(body):
    """dynfit's fold term from the residual alone (L(static) = L(simulator) − L(residual)) is the
    training's fold loss of the decoded clothing, static + head (the head cut by the outfit's
    mask, as the decoder cuts it), against the simulator, vertex by vertex; the head that
    decodes the simulator has none, and fold_scores' ratio is 1 there."""
    from types import SimpleNamespace

    import torch

    from capenet.dynfit import fold_scores, fold_terms
    from capenet.losses import uniform_laplacian
    from cape_addon.core.geometry import mesh_edges

    rng = np.random.default_rng(1)
    V = body.n_vertices
    edges = torch.from_numpy(mesh_edges(body.faces))
    mask = (rng.random(V) < 0.6).astype(np.float32)[None, :, None]  # the outfit's output mask
    sim = torch.from_numpy(rng.normal(size=(3, V, 3)).astype(np.float32) * mask)  # mm, zero off the mask
    static = torch.from_numpy(rng.normal(size=(3, V, 3)).astype(np.float32) * mask)  # the decoder zeroes it there too
    h = torch.from_numpy(rng.normal(size=(3, V, 3)).astype(np.float32))  # the head's raw output, everywhere
    target = sim - static
    vm = torch.from_numpy(rng.random(V) < 0.8)
    got, lp = fold_terms(h, target, uniform_laplacian(sim, edges), edges, vm)
    dec = static + h * torch.from_numpy(mask)
    want_lp = uniform_laplacian(dec, edges).norm(dim=-1)[:, vm]
    torch.testing.assert_close(lp, want_lp, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got, (want_lp - uniform_laplacian(sim, edges).norm(dim=-1)[:, vm]).abs(), rtol=1e-4, atol=1e-4)
    # fold_scores: rows two per frame (ANCHORS), the head here one whose output is its row's target
    T = np.repeat(target.numpy(), 2, 0).reshape(6, -1)
    head = SimpleNamespace(mlp=torch.nn.Identity(), basis=torch.from_numpy(T / 10.0))
    sc = fold_scores(head, np.eye(6, dtype=np.float32), T, uniform_laplacian(sim, edges).numpy(), edges.numpy(), vm.numpy())
    assert sc["val_fold_mm"] < 1e-4 and abs(sc["val_folds"] - 1) < 1e-5, sc
    bare = fold_scores(None, np.eye(6, dtype=np.float32), T, uniform_laplacian(sim, edges).numpy(), edges.numpy(), vm.numpy())
    want = uniform_laplacian(static, edges).norm(dim=-1)[:, vm].mean(1).sum() / uniform_laplacian(sim, edges).norm(dim=-1)[:, vm].mean(1).sum()
    assert bare["val_folds"] == pytest.approx(float(want), rel=1e-5), bare


def test_the_fold_term_brings_back_folds_a_plain_fit_cannot(tmp_path):
    """dynfit's epochs with the fold term: where what the pose-only clothing misses is fold detail
    the head's inputs cannot predict (fresh noise on every frame), the plain residual fit can only
    learn its mean (about zero) and leaves the clothing as smooth as the static part; with the
    fold term the head adds detail of the simulator's amplitude, and the fold gap falls."""
    from types import SimpleNamespace

    import torch

    from capenet.dynfit import ANCHORS, _epoch, fold_scores
    from capenet.losses import uniform_laplacian
    from cape_addon.core.geometry import mesh_edges

    n = 12  # a flat n × n grid of vertices, triangulated
    ij = np.arange(n * n).reshape(n, n)
    quads = np.stack([ij[:-1, :-1], ij[1:, :-1], ij[1:, 1:], ij[:-1, 1:]], -1).reshape(-1, 4)
    edges = mesh_edges(np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))
    V, N = n * n, 64
    rng = np.random.default_rng(0)
    smooth = np.sin(np.linspace(0, 2, V))[None, :, None] * np.ones((N, 1, 3))  # the static part (mm)
    sim = smooth + rng.normal(size=(N, V, 3))  # the simulator: that plus unpredictable detail
    lap = uniform_laplacian(torch.from_numpy(sim.astype(np.float32)), torch.from_numpy(edges)).numpy()
    rows = np.repeat(np.arange(N), ANCHORS)
    T = (sim - smooth)[rows].reshape(len(rows), -1).astype(np.float16)  # the residual, per (frame, anchor)
    X = rng.normal(size=(len(rows), 4)).astype(np.float32)  # inputs that tell nothing about it
    vm = np.ones(V, bool)
    gaps = {}
    for w in (0.0, 10.0):
        torch.manual_seed(0)
        head = torch.nn.Module()
        head.mlp = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.LeakyReLU(0.1), torch.nn.Linear(16, 8))
        head.basis = torch.nn.Parameter(torch.randn(8, V * 3) * 0.1)
        opt = torch.optim.Adam(head.parameters(), lr=3e-3)
        args = SimpleNamespace(batch=16, loss="l2norm", fold=w, inertia=0.0)
        for _ in range(60):
            _epoch(head, opt, X, T, torch.from_numpy(vm), V, args, rng,
                   lap=(lap, torch.from_numpy(edges)) if w else None)
        gaps[w] = fold_scores(head, X, T, lap, edges, vm)
    start = fold_scores(None, X, T, lap, edges, vm)["val_fold_mm"]
    assert gaps[0.0]["val_fold_mm"] > 0.6 * start, (start, gaps)  # the plain fit cannot bring the detail back
    assert gaps[10.0]["val_fold_mm"] < 0.6 * gaps[0.0]["val_fold_mm"], (start, gaps)
    assert gaps[10.0]["val_folds"] > 0.8 and gaps[0.0]["val_folds"] < 0.5, gaps


def test_kinematic_r2_finds_a_linear_response_and_nothing_in_noise():
    """The cross-validated share of per-vertex targets per-vertex linear maps of the kinematics
    explain: near 1 for a response linear in them, vertex by vertex (small pull towards the body
    part's map) or shared by a part's vertices and buried in noise (the part's map alone: only
    pooling the vertices finds it); about 0 for noise unrelated to them (fitted and scored on
    the same frames, noise would seem explained)."""
    from capenet.evaluate import kinematic_r2

    rng = np.random.default_rng(0)
    P, n, F = 40, 30, 6
    groups = np.arange(n) % 3
    X = [rng.normal(size=(P, n, F)) for _ in range(2)]
    W = rng.normal(size=(n, F, 3))
    lin = [(x, np.einsum("pvi,vij->pvj", x, W) + 0.05 * rng.normal(size=(P, n, 3))) for x in X]
    r2, ridge = kinematic_r2(lin, groups)
    assert r2 > 0.95 and ridge <= 0.1, (r2, ridge)
    shared = rng.normal(size=(3, F, 3))[groups] * 0.3  # one map per part, 1.5 times weaker than the noise
    weak = [(x, np.einsum("pvi,vij->pvj", x, shared) + rng.normal(size=(P, n, 3))) for x in X]
    r2, ridge = kinematic_r2(weak, groups)
    assert 0.25 < r2 < 0.4 and ridge >= 1, (r2, ridge)
    noise = [(x, rng.normal(size=(P, n, 3))) for x in X]
    r2, ridge = kinematic_r2(noise, groups)
    assert -0.02 < r2 < 0.005, (r2, ridge)


def test_tensorboard_events_hold_the_losses_validation_lr_and_pictures(tiny_data, tmp_path):
    """--tensorboard DIR writes the training losses, the learning rate, the validation errors and
    a picture of decoded frames at each validation; read back with tensorboard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    data, cfg = tiny_data
    tb = tmp_path / "tb"
    run_train(data, cfg, tmp_path / "run", "--epochs", "2", "--tensorboard", str(tb))
    ev = EventAccumulator(str(tb), size_guidance={"images": 0, "scalars": 0})
    ev.Reload()
    tags = ev.Tags()
    for t in ("train/recon", "train/kl", "train/lr", "val/ae_mean_mm", "val/ae_clothing_mm"):
        assert t in tags["scalars"], (t, tags["scalars"])
    vals = ev.Scalars("val/ae_mean_mm")
    assert len(vals) == 2 and all(np.isfinite(v.value) and v.value > 0 for v in vals)
    metrics = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    val_mm = [m["ae_mean_mm"] for m in metrics if m["kind"] == "val"]
    np.testing.assert_allclose([v.value for v in vals], val_mm, rtol=1e-6)  # the same numbers as metrics.jsonl
    steps = [m["step"] for m in metrics if m["kind"] == "train"]
    assert [s.step for s in ev.Scalars("train/recon")] == steps
    imgs = ev.Images("val/decoded_frames")
    assert len(imgs) == 2 and imgs[0].width > 100 and imgs[0].height > 100


def test_the_pca_ladder_finds_the_rank_of_the_garments():
    """make eval's PCA ladder: displacements spanned by 30 directions are reconstructed exactly
    from 30 PCA dimensions on and no better from more, worse from fewer; the equivalent latent
    size interpolates between rungs; the report says what size the target takes."""
    from capenet.evaluate import PCA, PCALadder, equivalent_latent
    from capenet.evaluate_report import pca_ladder_lines

    rng = np.random.default_rng(0)
    basis = rng.normal(size=(30, 50 * 3)) * np.linspace(3, 0.5, 30)[:, None] * 1e-3
    disp = (rng.normal(size=(400, 30)) @ basis).reshape(400, 50, 3).astype(np.float32)
    clothing = np.ones(50, bool)
    clothing[:5] = False
    pca = PCA(disp[:300], 40)
    ladder = PCALadder(pca, ks=(10, 20, 30, 40))
    for s in (300, 364):  # two batches, as make eval adds them
        ladder.add(disp[s:s + 64])
    lad = ladder.report(clothing)
    e = lad["ae_clothing_mm"]
    assert lad["latent"] == [10, 20, 30, 40] and e[0] > e[1] > e[2] and e[2] < 1e-3 * e[0] and e[3] < 1e-3 * e[0]
    truth = np.linalg.norm(pca.truncated(20).reconstruct(disp[300:]) - disp[300:], axis=-1)[:, clothing].mean() * 1000
    assert abs(e[1] - truth) < 1e-4 * truth
    assert equivalent_latent(lad, e[1]) == 20 and 10 < equivalent_latent(lad, (e[0] + e[1]) / 2) < 20
    assert equivalent_latent(lad, 2 * e[0]) is None
    rep = {"pca_by_latent": lad, "latent_size": 10, "pca": {"ae_clothing_mm": e[0]}, "cape": {"ae_clothing_mm": e[1]}}
    text = " ".join(pca_ladder_lines(rep))
    assert f"{0.85 * e[0]:.2f} mm" in text and "CAPE's" in text and "worth about 20" in text
