"""configs/paper.toml trains (issue 12): the official code's data normalisation and training
details, each tested on its own, and the paper's configuration (at tiny widths) learning a code
where the same configuration in raw metres collapses its posterior."""
import json
import os
import tomllib

import numpy as np
import pytest
import torch

from tests.test_train import TINY_NETWORK, run_train, tiny_data  # noqa: F401 (fixture)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _toml(d: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    return "\n".join(f"[{t}]\n" + "\n".join(f"{k} = {val(v)}" for k, v in tab.items()) for t, tab in d.items()) + "\n"


def paper_at_tiny_widths(**optim) -> dict:
    """configs/paper.toml with the tiny test network's widths (everything else the paper's)."""
    with open(os.path.join(ROOT, "configs", "paper.toml"), "rb") as fh:
        d = tomllib.load(fh)
    d["network"].update(tomllib.loads(TINY_NETWORK)["network"])
    d["optim"].update(optim)
    return d


def test_paper_config_trains_in_normalised_units(tiny_data, tmp_path):
    """configs/paper.toml at tiny widths (Adam at 3e-3 for its SGD schedule: 36 steps): the
    network's statistics are the training frames' (not validation's), and its posterior does
    not collapse (KL well above zero: the same configuration in raw metres, the paper.toml
    before, ends at ~0.04 nats; checked by hand with normalize = "none", unit = "m")."""
    from cape_addon.core.body import Body
    from capenet.checkpoint import load_checkpoint
    from capenet.mesh import build_hierarchy
    from capenet.nn.model import displacement_stats
    from capenet.train import Split

    data, _ = tiny_data
    cfg = tmp_path / "paper_tiny.toml"
    cfg.write_text(_toml(paper_at_tiny_widths(epochs=3, optimizer="adam", lr=3e-3, warmup_epochs=0, warmup_step=0.0)))
    run_train(data, cfg, tmp_path / "run")
    body = Body.load(data / "body.npz")
    model, _ = load_checkpoint(str(tmp_path / "run" / "last.pt"), build_hierarchy(body.vertices, body.faces))
    train = Split(str(data), "train")
    mean, std = displacement_stats(train.disp)
    for net in (model.encoder, model.decoder, model.discriminator):
        np.testing.assert_array_equal(net.norm_mean.numpy(), mean)
        np.testing.assert_array_equal(net.norm_std.numpy(), std)
    tr = [r for r in map(json.loads, open(tmp_path / "run" / "metrics.jsonl")) if r["kind"] == "train"]
    kl = np.mean([r["kl"] for r in tr[-4:]])
    assert kl > 0.15, kl


def _tiny_cape(tiny_data, **network):
    from cape_addon.core.body import Body
    from capenet.config import config_from_dict
    from capenet.mesh import build_hierarchy
    from capenet.nn.model import CAPE

    data, _ = tiny_data
    body = Body.load(data / "body.npz")
    d = tomllib.loads(TINY_NETWORK)
    d["network"].update(network)
    torch.manual_seed(0)
    return CAPE(build_hierarchy(body.vertices, body.faces), config_from_dict(d).network), body


def test_losses_in_std_units_are_the_losses_on_normalised_data(tiny_data):
    """unit = "std": reconstruction and edge losses equal the plain losses on the official
    code's normalised displacements ((d − mean) / std per vertex and coordinate)."""
    from capenet.losses import LossWeights, edge_loss, mesh_edges, recon_l1
    from capenet.training import generator_losses

    model, body = _tiny_cape(tiny_data)
    V = body.n_vertices
    g = torch.Generator().manual_seed(0)
    x, rec = 0.01 * torch.randn(4, V, 3, generator=g), 0.01 * torch.randn(4, V, 3, generator=g)
    mean, std = 0.005 * torch.randn(V, 3, generator=g), 0.002 + 0.01 * torch.rand(V, 3, generator=g)
    edges = torch.as_tensor(mesh_edges(body.faces))
    gen = lambda *a: (rec, torch.zeros(4, 6), torch.zeros(4, 6))  # noqa: E731
    w = LossWeights(kl=0.0, gan=0.0, unit="std")
    total, parts, _, _ = generator_losses(gen, None, x, None, None, edges, w, scale=1.0 / std)
    xn, rn = (x - mean) / std, (rec - mean) / std
    want = recon_l1(rn, xn) + edge_loss(rn, xn, edges)
    assert torch.allclose(total, want, rtol=1e-5)
    assert parts["recon"] == pytest.approx(float(recon_l1(rec, x)), rel=1e-5)  # logged in metres
    total_m, _, _, _ = generator_losses(gen, None, x, None, None, edges, LossWeights(kl=0.0, gan=0.0, unit="m"))
    assert not torch.allclose(total_m, want, rtol=1e-2)


def test_label_smoothing_targets_and_the_own_real_batch():
    """label_smoothing s: the discriminator's real target 1 − s and fake target s, the
    generator's adversarial target 1 − s; with its own real batch, that is what its real term sees."""
    import torch.nn.functional as F

    from capenet.losses import gan_loss
    from capenet.training import discriminator_loss

    logits_r, logits_f = torch.randn(3, 7), torch.randn(3, 7)
    disc = lambda x, p, o: logits_r if x is REAL else logits_f  # noqa: E731
    REAL, FAKE = torch.zeros(1), torch.ones(1)
    bce = F.binary_cross_entropy_with_logits
    got = discriminator_loss(disc, REAL, FAKE, None, None, smoothing=0.1)
    want = 0.5 * (bce(logits_r, torch.full_like(logits_r, 0.9)) + bce(logits_f, torch.full_like(logits_f, 0.1)))
    assert torch.allclose(got, want)
    assert torch.allclose(gan_loss(logits_f, True, 0.1), bce(logits_f, torch.full_like(logits_f, 0.9)))
    assert not torch.allclose(discriminator_loss(disc, REAL, FAKE, None, None), want)
    # real examples drawn on their own (d_real_batch = "own") are what the real term sees
    OTHER = torch.full((1,), 2.0)
    assert torch.allclose(discriminator_loss(disc, OTHER, FAKE, None, None, 0.1, real=(REAL, None, None)), want)


def test_fc_l2_reaches_only_the_generators_fc_kernels_and_clipping_bounds_both_steps(tiny_data):
    """fc_l2 adds fc_l2 · W to the gradient of the encoder's two FC heads and the decoder's FC
    and nothing else; grad_clip bounds the generator's and the discriminator's step."""
    from capenet.losses import LossWeights, mesh_edges
    from capenet.nn.model import fc_kernels
    from capenet.distributed import _Gen
    from capenet.training import train_step

    model, body = _tiny_cape(tiny_data)
    V = body.n_vertices
    g = torch.Generator().manual_seed(0)
    batch = (0.01 * torch.randn(4, V, 3, generator=g), torch.randn(4, 126, generator=g), torch.eye(4))
    edges = torch.as_tensor(mesh_edges(body.faces))
    w = LossWeights(unit="mm")
    gen_params = model.generator_parameters()
    grads = {}
    for lam in (0.0, 0.5):
        opt_g = torch.optim.SGD(gen_params, lr=0.0)
        opt_d = torch.optim.SGD(model.discriminator.parameters(), lr=0.0)
        torch.manual_seed(1)
        train_step(_Gen(model), model.discriminator, batch, opt_g, opt_d, edges, LossWeights(unit="m"), fc_l2=lam,
                   fc=fc_kernels(model))  # (metres: gradients ~1, so float32 leaves the difference exact to 1e-6)
        grads[lam] = [p.grad.clone() for p in gen_params]
    fc = {id(p) for p in fc_kernels(model)}
    assert len(fc) == 3
    for p, a, b in zip(gen_params, grads[0.0], grads[0.5]):
        want = 0.5 * p.detach() if id(p) in fc else torch.zeros_like(p)
        assert torch.allclose(b - a, want, atol=1e-5), (p.shape, float((b - a - want).abs().max()))
    # clipping: with SGD at rate 1, each network moves by at most the clip norm
    for clip in (0.0, 1e-4):
        m2, _ = _tiny_cape(tiny_data)
        before = [p.detach().clone() for p in m2.parameters()]
        torch.manual_seed(1)
        train_step(_Gen(m2), m2.discriminator, batch, torch.optim.SGD(m2.generator_parameters(), lr=1.0),
                   torch.optim.SGD(m2.discriminator.parameters(), lr=1.0), edges, w, grad_clip=clip)
        moved = {}
        for (n, p), b in zip(m2.named_parameters(), before):
            key = "d" if n.startswith("discriminator.") else "g" if not n.startswith("latent_classifier.") else "c"
            moved[key] = moved.get(key, 0.0) + float((p.detach() - b).pow(2).sum())
        if clip:
            assert moved["g"] ** 0.5 <= 1.01 * clip and moved["d"] ** 0.5 <= 1.01 * clip, moved
        else:
            assert moved["g"] ** 0.5 > 10 * 1e-4 and moved["d"] ** 0.5 > 10 * 1e-4, moved


def test_the_discriminator_draws_its_real_batch_on_its_own(tiny_data, tmp_path, monkeypatch):
    """d_real_batch = "own": each step's real examples for the discriminator are other frames
    than the generator's batch, together a permutation of the training frames over an epoch."""
    import capenet.train as train_mod

    data, _ = tiny_data
    seen = []
    real_step = train_mod.train_step

    def spy(gen, disc, batch, *a, real=None, **k):
        seen.append((batch[0].clone(), None if real is None else real[0].clone()))
        return real_step(gen, disc, batch, *a, real=real, **k)

    monkeypatch.setattr(train_mod, "train_step", spy)
    cfg = tmp_path / "c.toml"
    for mode in ("same", "own"):
        seen.clear()
        cfg.write_text(_toml(paper_at_tiny_widths(epochs=1, d_real_batch=mode)))
        run_train(data, cfg, tmp_path / mode)
        if mode == "same":
            assert all(r is None for _, r in seen)
            continue
        assert all(r is not None and r.shape == b.shape and not torch.equal(r, b) for b, r in seen)
        train = train_mod.Split(str(data), "train")
        key = lambda t: [float(v) for v in t.reshape(len(t), -1)[:, :4].sum(1)]  # noqa: E731
        frames = {round(v, 7) for _, r in seen for v in key(r)}
        assert len(frames) == len(seen) * len(seen[0][1])  # no frame twice in the epoch
        everything = {round(v, 7) for v in key(torch.from_numpy(np.asarray(train.disp)))}
        assert frames <= everything
