"""One optimisation step of the CAPE VAE-GAN: a generator (encoder + decoder) step against a
frozen discriminator, then a discriminator step (cape-spec "Losses and optimiser")."""
from __future__ import annotations

import torch

from .losses import (
    LossWeights, classifier_loss, confusion_loss, edge_loss, fold_loss, gan_loss, inside_penalty, kl_divergence, recon_l1,
)


def generator_losses(gen, disc, x, pose, outfit, edges, w: LossWeights, x_enc=None, clf=None, normals=None, scale=None):
    """Losses of the generator on a batch; ``gen(x, pose, outfit) -> (recon, mu, logvar)``.

    ``x_enc`` (B, V, 3) metres, optional: what the encoder sees instead of ``x`` (another frame
    of the same garment instance, see ``OptimConfig.encode_other_frame``); the decoder's output
    is still compared with ``x``, decoded with ``x``'s pose and outfit. ``clf``: the latent
    outfit classifier (frozen here) the encoder is to confuse (weight ``w.adv``). ``normals``
    (V, 3): the body's rest normals, for the inside penalty (weight ``w.inside``). ``scale``:
    metres → the loss unit, a number (default ``w.length_scale``) or a (V, 3) tensor (1 / the
    training std, for ``w.unit == "std"``: the losses of the official code's normalised data,
    whose mean cancels in every difference). Logged losses are in metres.
    Returns (total, dict of floats, reconstruction, mu)."""
    recon, mu, logvar = gen(x if x_enc is None else x_enc, pose, outfit)
    k = w.length_scale if scale is None else scale
    if isinstance(k, torch.Tensor):
        l_rec, l_edge = recon_l1(recon * k, x * k), edge_loss(recon * k, x * k, edges)
        with torch.no_grad():  # the same in metres, for the logs only (no graph kept)
            m_rec, m_edge = recon_l1(recon, x).item(), edge_loss(recon, x, edges).item()
    else:
        l_rec, l_edge = k * recon_l1(recon, x), k * edge_loss(recon, x, edges)
        m_rec, m_edge = l_rec.item() / k, l_edge.item() / k
    l_kl = kl_divergence(mu, logvar)
    total = w.recon * l_rec + w.edge * l_edge + w.kl * l_kl
    parts = {"recon": m_rec, "edge": m_edge, "kl": l_kl.item()}  # metres, for logs
    if disc is not None and w.gan > 0:
        l_g = gan_loss(disc(recon, pose, outfit), real=True, smoothing=w.label_smoothing)
        total = total + w.gan * l_g
        parts["gan_g"] = l_g.item()
    if normals is not None and w.inside > 0:
        l_in = inside_penalty(recon * k, normals)
        total = total + w.inside * l_in
        with torch.no_grad():
            parts["inside"] = inside_penalty(recon, normals).item()  # metres, for the logs
    if w.fold > 0:
        l_f = fold_loss(recon * k, x * k, edges)
        total = total + w.fold * l_f
        if isinstance(k, torch.Tensor):
            with torch.no_grad():
                parts["fold"] = fold_loss(recon, x, edges).item()  # metres, for the logs
        else:  # a number: the loss scales with it (as recon and edge above)
            parts["fold"] = l_f.item() / k
    if clf is not None and w.adv > 0:
        l_a = confusion_loss(clf(mu))
        total = total + w.adv * l_a
        parts["adv_g"] = l_a.item()
    parts["total"] = total.item()
    return total, parts, recon, mu


def discriminator_loss(disc, x, recon, pose, outfit, smoothing: float = 0.0, real=None):
    """Sigmoid cross-entropy of real vs reconstructed displacements (unweighted; targets smoothed
    by ``smoothing``). ``real`` = (x, pose, outfit): the real examples and their conditions,
    when drawn on their own (default: the generator's batch ``x``, ``pose``, ``outfit``)."""
    xr, pr, orr = real if real is not None else (x, pose, outfit)
    return 0.5 * (gan_loss(disc(xr, pr, orr), True, smoothing) + gan_loss(disc(recon.detach(), pose, outfit), False, smoothing))


def fc_penalty(kernels) -> torch.Tensor:
    """Σ ½‖W‖² over the given kernels (the official code's L2 regulariser, before its weight)."""
    return 0.5 * sum(W.pow(2).sum() for W in kernels)


def train_step(gen, disc, batch, opt_g, opt_d, edges, w: LossWeights, disc_train=None, grad_clip: float = 0.0,
               clf=None, opt_c=None, normals=None, clf_train=None, scale=None, real=None, fc_l2: float = 0.0,
               fc=None) -> dict:
    """One G step, then one D step and one latent-classifier step, on
    ``batch = (x (B,V,3), pose (B,126), outfit (B,n))``, or ``(x, pose, outfit, x_enc)`` where the
    encoder sees ``x_enc`` (see :func:`generator_losses`).

    ``disc`` is the discriminator used (frozen) in the generator's adversarial term;
    ``disc_train`` the one trained in the D step (its DistributedDataParallel wrapper when
    training on several devices; default ``disc``). ``opt_d=None`` or ``w.gan == 0`` skips D.
    ``clf`` / ``opt_c``: the latent outfit classifier and its optimiser (skipped when
    ``w.adv == 0``): the encoder's code is confused against it, then it learns from the code;
    ``clf_train``: the classifier trained in that step (its DistributedDataParallel wrapper on
    several devices, as ``disc_train``; default ``clf``).
    ``normals``: the body's rest normals (V, 3) for the inside penalty. ``scale``: metres → the
    loss unit (see :func:`generator_losses`). ``real``: the discriminator's own real examples
    (x, pose, outfit), else it sees the generator's batch. ``fc_l2`` · :func:`fc_penalty` of the
    kernels ``fc`` is added to the generator's loss. ``grad_clip`` clips the generator's and the
    discriminator's gradient norms.
    """
    x, pose, outfit = batch[:3]
    x_enc = batch[3] if len(batch) > 3 else None
    use_gan = disc is not None and opt_d is not None and w.gan > 0
    use_adv = clf is not None and opt_c is not None and w.adv > 0
    d_params = (list(disc.parameters()) if disc is not None else []) + (list(clf.parameters()) if use_adv else [])
    for p in d_params:
        p.requires_grad_(False)
    try:
        total, parts, recon, mu = generator_losses(gen, disc if use_gan else None, x, pose, outfit, edges, w, x_enc=x_enc,
                                                   clf=clf if use_adv else None, normals=normals, scale=scale)
        if fc_l2 and fc:
            l_fc = fc_penalty(fc)
            total = total + fc_l2 * l_fc
            parts["fc_l2"] = l_fc.item()
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite generator loss {parts}")
        opt_g.zero_grad(set_to_none=True)
        total.backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_([p for g in opt_g.param_groups for p in g["params"]], grad_clip)
        opt_g.step()
    finally:
        for p in d_params:
            p.requires_grad_(True)
    if use_gan:
        l_d = discriminator_loss(disc_train or disc, x, recon, pose, outfit, w.label_smoothing, real)
        opt_d.zero_grad(set_to_none=True)
        (w.gan * l_d).backward()
        if grad_clip:
            torch.nn.utils.clip_grad_norm_([p for g in opt_d.param_groups for p in g["params"]], grad_clip)
        opt_d.step()
        parts["gan_d"] = l_d.item()
    if use_adv:
        l_c = classifier_loss((clf if clf_train is None else clf_train)(mu.detach()), outfit)
        opt_c.zero_grad(set_to_none=True)
        l_c.backward()
        opt_c.step()
        parts["adv_c"] = l_c.item()
    return parts
