"""Losses of SPEC §6: L_r (Eq. 22), L_d (Eq. 23), L = alpha L_r + beta L_d (Eq. 24), and the
spatial cross-entropy L_ce; and, for training only, the soft-argmax displacement term L_sa."""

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


def cross_entropy_loss(logits, ogm_gt, valid, truth_power: float = 1.0):
    """Mean over valid steps of CE(softmax over the grid of the logits, O_gt / sum O_gt).
    `truth_power` (training only, 1 in SPEC §6) raises `O_gt` to that power first: its
    Gaussian blob of one cell becomes one of `1 / sqrt(truth_power)` cells (cut where the
    one-cell blob was cut)."""
    n, t = valid.shape
    log_p = F.log_softmax(logits.reshape(n, t, -1), dim=-1)
    q = ogm_gt.reshape(n, t, -1)
    if truth_power != 1.0:
        q = q.pow(truth_power)
    q = q / q.sum(-1, keepdim=True).clamp_min(1e-12)
    ce = -(q * log_p).sum(-1)
    return (valid * ce).sum() / valid.sum().clamp_min(1.0)


def soft_argmax_loss(logits, ogm_gt, valid, cell_m: float):
    """L_sa: mean over valid steps of the distance in metres between the expectation of the
    spatial softmax of the logits and the centroid of O_gt (the true position, up to the
    blob's cut at the border). A training-only term beyond SPEC §6: it is not part of the
    weights contract and the engine does not compute it."""
    n, t, h, w = logits.shape
    p = F.softmax(logits.reshape(n, t, -1), dim=-1).reshape(n, t, h, w)
    q = ogm_gt / ogm_gt.sum((-2, -1), keepdim=True).clamp_min(1e-12)
    rows = torch.arange(h, dtype=logits.dtype, device=logits.device)
    cols = torch.arange(w, dtype=logits.dtype, device=logits.device)

    def centre(m):
        return torch.stack([(m.sum(-1) * rows).sum(-1), (m.sum(-2) * cols).sum(-1)], dim=-1)

    d = cell_m * (centre(p) - centre(q)).pow(2).sum(-1).add(1e-12).sqrt()
    return (valid * d).sum() / valid.sum().clamp_min(1.0)


def losses(out: dict, ogm_gt, valid, cfg, lambda_sa: float = 0.0, ogm_gt_d=None,
           truth_power: float = 1.0) -> dict:
    """All four losses of SPEC §6 and the training objective `total = L + lambda_ce L_ce`
    (`+ lambda_sa L_sa` when `lambda_sa > 0`). `ogm_gt` is in the frame of the predicted maps;
    `ogm_gt_d`, where given, the same OGMs in the target frame on the observed grid, which is
    what `L_d` compares with the GDAS (`rasterize`'s `ogm_gt_d`; None: `ogm_gt` is that)."""
    l_r = reconstruction_loss(out["ogm"], ogm_gt, valid)
    if "gdas" in out:
        l_d = interactive_loss(ogm_gt if ogm_gt_d is None else ogm_gt_d, out["mask"], out["gdas"], valid)
    else:
        l_d = torch.zeros((), dtype=ogm_gt.dtype, device=ogm_gt.device)
    l_total = cfg.alpha * l_r + cfg.beta * l_d
    l_ce = cross_entropy_loss(out["logits"], ogm_gt, valid, truth_power)
    out_losses = {"l_r": l_r, "l_d": l_d, "l": l_total, "l_ce": l_ce, "total": l_total + cfg.lambda_ce * l_ce}
    if lambda_sa > 0:
        l_sa = soft_argmax_loss(out["logits"], ogm_gt, valid, cfg.extent_m / cfg.grid)
        out_losses["l_sa"] = l_sa
        out_losses["total"] = out_losses["total"] + lambda_sa * l_sa
    return out_losses
