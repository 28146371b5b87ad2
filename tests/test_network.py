"""The CAPE network in PyTorch: the paper's shapes on a 6,890-vertex mesh, training works."""
import numpy as np
import pytest
import torch

from capenet.losses import LossWeights, mesh_edges
from capenet.nn.graph import ChebConv, GroupNorm, MeshGraph, export_mode
from capenet.nn.model import CAPE, CapeConfig
from capenet.training import train_step


@pytest.fixture(scope="module")
def net(dec_hier):
    torch.manual_seed(0)
    return CAPE(dec_hier, CapeConfig())


def batch(B, V, seed=0, n_outfits=4):
    g = torch.Generator().manual_seed(seed)
    x = 0.01 * torch.randn(B, V, 3, generator=g)
    pose = torch.randn(B, 126, generator=g)
    outfit = torch.nn.functional.one_hot(torch.randint(0, n_outfits, (B,), generator=g), n_outfits).float()
    return x, pose, outfit


def test_paper_shapes_on_6890_vertices(net, dec_hier):
    assert dec_hier.sizes() == [6890, 3445, 1723, 862, 431]
    cfg = net.cfg
    assert (cfg.nz, cfg.pose_emb, cfg.outfit_emb, cfg.K, cfg.Kd) == (18, 24, 8, 2, 3)
    assert net.decoder.fc.out_features == 64 * 862  # FC to 64 x 862
    x, pose, outfit = batch(2, 6890)
    with torch.no_grad():
        mu, logvar = net.encoder(x)
        assert mu.shape == logvar.shape == (2, 18)  # encoder heads 18
        out = net.decoder(mu, pose, outfit)
        assert out.shape == (2, 6890, 3)
        p = net.discriminator(x, pose, outfit)
        assert p.shape == (2, 431)  # 1 x 431 patch logits per example
    # pose and outfit embeddings: 126 -> 63 -> 24, 4 -> 8
    assert [m.out_features for m in net.decoder.cond.pose if isinstance(m, torch.nn.Linear)] == [63, 24]
    assert net.decoder.cond.outfit.out_features == 8
    # residual blocks: 2 per level at 512, 256, 128, 64 channels; conditions tiled before each
    widths = [b.lin2.out_features for b in net.decoder.blocks]
    assert widths == [512, 512, 256, 256, 128, 128, 64, 64]
    assert all(b.lin1.in_features == c + 32 for b, c in zip(net.decoder.blocks, [512, 512, 512, 256, 256, 128, 128, 64]))
    assert net.decoder.out_bias.shape == (6890, 3)


def test_condition_changes_the_output(net):
    x, pose, outfit = batch(2, 6890)
    z = torch.zeros(2, 18)
    with torch.no_grad():
        a = net.decoder(z, pose, outfit)
        b = net.decoder(z, pose * 0.5, outfit)
        c = net.decoder(z, pose, outfit.flip(1))
    assert (a - b).abs().max() > 1e-6 and (a - c).abs().max() > 1e-6


def test_cheb_conv_sides_agree_and_match_dense_polynomial(dec_hier):
    """Input-side recurrence, output-side Clenshaw, export-mode gathers and the dense Chebyshev
    polynomial of L̃ all agree."""
    import scipy.sparse as sp

    torch.manual_seed(1)
    g = MeshGraph(dec_hier)
    L = torch.tensor((dec_hier.laplacian(2) - sp.eye(1723)).toarray(), dtype=torch.float64)
    lap = lambda t: torch.einsum("uv,vbc->ubc", L, t)  # noqa: E731
    for K in (1, 2, 3):
        for cin, cout in ((4, 7), (7, 4)):
            conv = ChebConv(g, 2, cin, cout, K).double()
            x = torch.randn(1723, 2, cin, dtype=torch.float64)  # (V, B, C)
            terms = [x, lap(x)]
            for _ in range(2, K):
                terms.append(2 * lap(terms[-1]) - terms[-2])
            want = conv.lin(torch.cat(terms[:K], -1))
            for side in (True, False):
                conv.input_side = side
                torch.testing.assert_close(conv(x), want, atol=1e-6, rtol=0)  # L̃ weights are float32
                with export_mode(conv):
                    torch.testing.assert_close(conv(x), want, atol=1e-6, rtol=0)


def test_sampling_ops_match_the_hierarchy(dec_hier):
    g = MeshGraph(dec_hier)
    x = np.random.default_rng(0).normal(size=(2, 3445, 5))
    xt = torch.tensor(x.transpose(1, 0, 2), dtype=torch.float32)  # (V, B, C)
    for mode in (False, True):
        g.export = mode
        up = g.upsample(xt, 1).numpy().transpose(1, 0, 2)
        np.testing.assert_allclose(up, dec_hier.upsample(x, 1), atol=1e-5)
        down = g.downsample(torch.tensor(up.transpose(1, 0, 2)), 1).numpy().transpose(1, 0, 2)
        np.testing.assert_allclose(down, dec_hier.downsample(up, 1), atol=1e-6)


def test_group_norm_matches_torch():
    gn = GroupNorm(96)
    with torch.no_grad():
        gn.weight.normal_()
        gn.bias.normal_()
    ref = torch.nn.GroupNorm(gn.groups, 96)
    ref.load_state_dict(gn.state_dict())
    x = torch.randn(50, 3, 96) * 3 + 1  # (V, B, C)
    want = ref(x.permute(1, 2, 0)).permute(2, 0, 1)
    torch.testing.assert_close(gn(x), want, atol=1e-4, rtol=1e-4)
    # node-constant channels passed as `const` equal normalising the tiled concatenation
    const = torch.randn(3, 17)
    xx = x[..., :79]
    y, c = gn(xx, const)
    full = torch.cat([xx, const[None].expand(50, -1, -1)], -1)
    want = ref(full.permute(1, 2, 0)).permute(2, 0, 1)
    torch.testing.assert_close(y, want[..., :79], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(c[None].expand(50, -1, -1), want[..., 79:], atol=1e-4, rtol=1e-4)
    assert GroupNorm(544).groups == 32 and GroupNorm(32).groups == 32 and GroupNorm(50).groups == 25


def test_conditional_block_equals_the_literal_concatenation(net):
    """The factored block (condition as a per-example bias) is the paper's block exactly."""
    torch.manual_seed(2)
    for blk in (net.decoder.blocks[0], net.decoder.blocks[2], net.decoder.blocks[-1]):
        for p in blk.parameters():
            torch.nn.init.normal_(p, std=0.3)
        V_in = net.graph.sizes[blk.upsample_from if blk.upsample_from is not None else blk.level]
        x = torch.randn(V_in, 2, blk.c_in)
        cond = torch.randn(2, 32) * 2
        with torch.no_grad():
            torch.testing.assert_close(blk(x, cond), blk.forward_concat(x, cond), atol=2e-4, rtol=1e-4)


def test_training_step_lowers_the_loss_and_reaches_every_parameter(dec_hier, dec_mesh):
    torch.manual_seed(0)
    cfg = CapeConfig(enc_channels=[[16], [16, 16], [16, 32], [32, 32]], dec_channels=[32, 16, 16, 16],
                     disc_channels=[8, 8, 16, 16], dec_fc=8, enc_out=8)
    model = CAPE(dec_hier, cfg)
    edges = torch.as_tensor(mesh_edges(dec_mesh[1]))
    w = LossWeights(adv=0.1)
    opt_g = torch.optim.Adam(model.generator_parameters(), lr=1e-3)
    opt_d = torch.optim.Adam(model.discriminator.parameters(), lr=1e-4)
    opt_c = torch.optim.Adam(model.latent_classifier.parameters(), lr=1e-3)
    # a fixed small batch of smooth displacement fields
    V = torch.as_tensor(dec_mesh[0], dtype=torch.float32)
    x = torch.stack([0.02 * torch.sin(3 * V[:, [2, 0, 1]] + k) for k in range(4)])
    _, pose, outfit = batch(4, 6890)
    # gradients reach every parameter (G, D and the latent outfit classifier) after one backward of each
    from capenet.losses import classifier_loss
    from capenet.training import discriminator_loss, generator_losses

    total, parts, recon, mu = generator_losses(model, model.discriminator, x, pose, outfit, edges, w, clf=model.latent_classifier)
    assert "adv_g" in parts
    total.backward()
    discriminator_loss(model.discriminator, x, recon, pose, outfit).backward()
    classifier_loss(model.latent_classifier(mu.detach()), outfit).backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not dead, f"no gradient reaches {dead}"
    model.zero_grad()
    step = lambda: train_step(model, model.discriminator, (x, pose, outfit), opt_g, opt_d, edges, w,  # noqa: E731
                              clf=model.latent_classifier, opt_c=opt_c)
    first = step()
    for _ in range(14):
        last = step()
    assert last["recon"] + last["edge"] < 0.7 * (first["recon"] + first["edge"]), (first, last)
    assert np.isfinite(last["gan_d"]) and np.isfinite(last["adv_c"]) and np.isfinite(last["adv_g"])


def test_confusion_and_classifier_losses():
    """The encoder's confusion loss is log K for a prediction that says nothing and grows with
    confidence, whichever class it is confident in; the classifier's is plain cross-entropy."""
    from capenet.losses import classifier_loss, confusion_loss

    flat = torch.zeros(5, 4)
    assert abs(confusion_loss(flat).item() - np.log(4)) < 1e-6
    sure = torch.tensor([[5.0, 0, 0, 0], [0, 0, 5.0, 0]])
    assert confusion_loss(sure).item() > np.log(4) + 0.5
    onehot = torch.eye(4)[[0, 2]]
    assert classifier_loss(sure, onehot).item() < 0.05 < classifier_loss(sure, torch.eye(4)[[1, 3]]).item()
    g = torch.tensor([[1.0, -1.0, 0.5, 0.0]], requires_grad=True)
    confusion_loss(g).backward()
    assert g.grad[0, 0] > 0 and g.grad[0, 1] < 0  # descending it flattens the prediction


def test_encoder_input_scale_makes_the_code_depend_on_the_input(dec_hier, dec_mesh):
    """Displacements in metres are ~0.01: the literal encoder (scale 1) maps distinct garments to
    nearly the same code, the scaled one (the shipped config's 100) tells them apart; the scale
    is the same as feeding centimetres."""
    V = torch.as_tensor(dec_mesh[0], dtype=torch.float32)
    x = torch.stack([0.02 * torch.sin(3 * V[:, [2, 0, 1]] + k) for k in range(4)])
    spread = {}
    for s in (1.0, 100.0):
        torch.manual_seed(0)
        cfg = CapeConfig(enc_channels=[[16], [16, 16], [16, 32], [32, 32]], dec_channels=[32, 16, 16, 16],
                         disc_channels=[8, 8, 16, 16], dec_fc=8, enc_out=8, enc_input_scale=s)
        enc = CAPE(dec_hier, cfg).encoder
        with torch.no_grad():
            mu, _ = enc(x)
            if s != 1.0:
                enc.input_scale = 1.0
                np.testing.assert_allclose(enc(100.0 * x)[0].numpy(), mu.numpy(), rtol=1e-5, atol=1e-6)
        spread[s] = float(mu.std(0).mean())
    assert spread[100.0] > 20 * spread[1.0], spread


def test_fold_loss_asks_for_the_folds_amplitude_not_their_phase(dec_mesh):
    """The fold loss is the per-vertex gap in Laplacian magnitude: a field with the true folds
    shifted by half a wavelength (negated) costs nothing or little, the smoothed field (the median
    garment an L1 loss settles on) costs its fold amplitude, and descending it on the smooth
    field brings the folds back. Its Laplacian is make eval's (``fold_measure``)."""
    from capenet.evaluate import fold_measure
    from capenet.losses import fold_loss, uniform_laplacian

    V, F = dec_mesh
    edges = torch.as_tensor(mesh_edges(F))
    P = torch.as_tensor(V, dtype=torch.float64)
    smooth = 0.02 * torch.stack([torch.sin(2 * P[:, [2, 0, 1]])])
    folds = 0.004 * torch.sin(60 * P[:, [1, 2, 0]])[None]
    x = smooth + folds
    everywhere = np.ones(len(V), bool)
    lap = uniform_laplacian(x, edges)
    assert abs(lap.norm(dim=-1).mean().item() * 1000 - fold_measure(x.numpy(), edges.numpy(), everywhere)) < 1e-6
    assert fold_loss(-x, x, edges).item() < 1e-9
    assert fold_loss(smooth - folds, x, edges).item() < 0.2 * fold_loss(smooth, x, edges).item()
    assert fold_loss(smooth, x, edges).item() > 0.5 * uniform_laplacian(folds, edges).norm(dim=-1).mean().item()
    y = smooth.clone().requires_grad_(True)
    opt = torch.optim.Adam([y], lr=2e-4)
    start = fold_loss(y, x, edges).item()
    for _ in range(30):
        opt.zero_grad()
        fold_loss(y, x, edges).backward()
        opt.step()
    assert fold_loss(y, x, edges).item() < 0.5 * start
