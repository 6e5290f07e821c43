"""Losses of SPEC §6: L_r (Eq. 22), L_d (Eq. 23), L = alpha L_r + beta L_d (Eq. 24), and the
spatial cross-entropy L_ce."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def reconstruction_loss(ogm_hat, ogm_gt, valid):
    """L_r = sum(valid (O_hat - O_gt)^2) / (N H W T); valid is [N, T]."""
    n, t, h, w = ogm_gt.shape
    return (valid[:, :, None, None] * (ogm_hat - ogm_gt) ** 2).sum() / (n * h * w * t)


def interactive_loss(ogm_gt, mask, gdas, valid):
    """L_d = sum(valid |O_gt M_c D|) / (N H W T)."""
    n, t, h, w = ogm_gt.shape
    return (valid[:, :, None, None] * (ogm_gt * mask * gdas).abs()).sum() / (n * h * w * t)


def cross_entropy_loss(logits, ogm_gt, valid):
    """Mean over valid steps of CE(softmax over the grid of the logits, O_gt / sum O_gt)."""
    n, t = valid.shape
    log_p = F.log_softmax(logits.reshape(n, t, -1), dim=-1)
    q = ogm_gt.reshape(n, t, -1)
    q = q / q.sum(-1, keepdim=True).clamp_min(1e-12)
    ce = -(q * log_p).sum(-1)
    return (valid * ce).sum() / valid.sum().clamp_min(1.0)


def losses(out: dict, ogm_gt, valid, cfg) -> dict:
    """All four losses and the training objective `total = L + lambda_ce L_ce`."""
    l_r = reconstruction_loss(out["ogm"], ogm_gt, valid)
    if "gdas" in out:
        l_d = interactive_loss(ogm_gt, out["mask"], out["gdas"], valid)
    else:
        l_d = torch.zeros((), dtype=ogm_gt.dtype, device=ogm_gt.device)
    l_total = cfg.alpha * l_r + cfg.beta * l_d
    l_ce = cross_entropy_loss(out["logits"], ogm_gt, valid)
    return {"l_r": l_r, "l_d": l_d, "l": l_total, "l_ce": l_ce, "total": l_total + cfg.lambda_ce * l_ce}
