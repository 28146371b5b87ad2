"""One optimisation step of the CAPE VAE-GAN (generator and discriminator)."""
from __future__ import annotations

import torch

from .losses import LossWeights, edge_loss, gan_loss, kl_divergence, recon_l1


def generator_losses(model, x, pose, outfit, edges, w: LossWeights, use_gan: bool = True):
    """Losses of the encoder + decoder on a batch. Returns (total, dict of floats, reconstruction)."""
    recon, mu, logvar = model(x, pose, outfit)
    l_rec = recon_l1(recon, x)
    l_edge = edge_loss(recon, x, edges)
    l_kl = kl_divergence(mu, logvar)
    total = w.recon * l_rec + w.edge * l_edge + w.kl * l_kl
    parts = {"recon": l_rec.item(), "edge": l_edge.item(), "kl": l_kl.item()}
    if use_gan and w.gan > 0:
        l_g = gan_loss(model.discriminator(recon, pose, outfit), real=True)
        total = total + w.gan * l_g
        parts["gan_g"] = l_g.item()
    parts["total"] = total.item()
    return total, parts, recon


def discriminator_loss(model, x, recon, pose, outfit, w: LossWeights):
    real = model.discriminator(x, pose, outfit)
    fake = model.discriminator(recon.detach(), pose, outfit)
    return w.gan * 0.5 * (gan_loss(real, True) + gan_loss(fake, False))


def train_step(model, batch, opt_g, opt_d, edges, w: LossWeights) -> dict:
    """One G step then one D step on ``batch = (x (B,V,3), pose (B,126), outfit (B,n))``."""
    x, pose, outfit = batch
    model.train()
    use_gan = opt_d is not None and w.gan > 0
    # freeze D while the generator adapts to it
    for p in model.discriminator.parameters():
        p.requires_grad_(False)
    total, parts, recon = generator_losses(model, x, pose, outfit, edges, w, use_gan)
    opt_g.zero_grad(set_to_none=True)
    total.backward()
    opt_g.step()
    for p in model.discriminator.parameters():
        p.requires_grad_(True)
    if use_gan:
        l_d = discriminator_loss(model, x, recon, pose, outfit, w)
        opt_d.zero_grad(set_to_none=True)
        l_d.backward()
        opt_d.step()
        parts["gan_d"] = l_d.item() / w.gan
    return parts
