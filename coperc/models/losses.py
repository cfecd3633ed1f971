"""Losses of TVB (paper Eq. 9, 10, 14) and of the CVT baseline.

TVB's total is  l1 L_r + beta (l2 L_KL + l3 L_J) + fused_weight L_seg(fused) + iou_weight L_IoU(fused).

- L_r: segmentation loss of the candidate decoded from the posterior sample zK (the ELBO's
  reconstruction term).
- L_KL and L_J: how coperc reads the paper's split of the KL term. With flows the posterior
  density at zK is log q_K(zK) = log q0(z0) - sum_k log|det J_k|, so the correct single-sample
  estimate KL(q_K || p) ~= log q0(z0) - sum_k log|det J_k| - log p(zK | x) splits into
      L_KL = log q0(z0) - log p(zK | x)      (densities evaluated where each lives: q0 at z0, p at zK)
      L_J  = -sum_k log|det J_k|             (the flow's Jacobian term, as in cFlow's loss)
  With l2 == l3 their weighted sum is exactly that estimate; l3 != l2 re-weights the flow's
  volume term alone. cFlow instead uses analytic KL(q0 || p) - sum log|det J|, which evaluates
  the prior at the wrong point and is only an approximation. With no flow (K = 0), L_J = 0 and
  L_KL is the analytic Gaussian KL, the exact expectation of the single-sample form.
  beta ramps from 0 to 1 over `kl_warmup_steps`; with `free_nats` > 0 the KL part gets no gradient
  while the batch-mean KL estimate is below `free_nats`.
- L_seg: sigmoid focal loss with per-class positive weights (classes overlap, so each channel is a
  binary problem); gamma = 0 gives per-class weighted BCE.
- L_IoU (Eq. 14): 1 - soft IoU of the fused probabilities, per sample and class, averaged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from coperc.models.cflow import gaussian_kl, gaussian_log_prob
from coperc.models.config import ModelConfig


def _align(t: torch.Tensor, ndim: int, lead: int) -> torch.Tensor:
    """Insert unit axes after the batch axis of `t` (B + `lead` dims) so that it broadcasts to `ndim` dims."""
    return t.reshape(t.shape[:1] + (1,) * (ndim - lead - 1) + t.shape[1:])


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: torch.Tensor,
                      gamma: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Focal / weighted BCE, mean over (visible) cells and classes.

    logits (B, [N,] 3, H, W); target (B, 3, H, W) in {0, 1}; pos_weight (3,); mask (B, H, W) or None.
    """
    target = _align(target, logits.ndim, 3).expand_as(logits)
    loss = F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight[:, None, None],
                                              reduction="none")
    if gamma > 0:
        p = torch.sigmoid(logits)
        p_true = p * target + (1.0 - p) * (1.0 - target)
        loss = loss * (1.0 - p_true) ** gamma
    if mask is None:
        return loss.mean()
    weight = _align(mask, logits.ndim, 2).expand_as(logits)
    return (loss * weight).sum() / weight.sum().clamp_min(1.0)


def soft_iou_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
                  smooth: float = 1.0) -> torch.Tensor:
    """1 - soft IoU (Eq. 14) of sigmoid(logits) against target, per sample and class, averaged.

    logits, target (B, 3, H, W); mask (B, H, W) or None. `smooth` keeps empty classes finite
    (an empty target is met exactly by an empty prediction).
    """
    p = torch.sigmoid(logits)
    weight = 1.0 if mask is None else mask[:, None]
    inter = (p * target * weight).sum(dim=(2, 3))
    union = ((p + target - p * target) * weight).sum(dim=(2, 3))
    return 1.0 - ((inter + smooth) / (union + smooth)).mean()


def kl_terms(z0: torch.Tensor, zk: torch.Tensor, log_det: torch.Tensor,
             mu_q: torch.Tensor, log_sigma_q: torch.Tensor,
             mu_p: torch.Tensor, log_sigma_p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Single-sample (L_KL, L_J) per sample, each (B, S); their sum estimates KL(q_K || p).

    z0 (B, S, D) drawn from q0 = N(mu_q, sigma_q), zk the flowed sample, log_det = sum_k log|det J_k| (B, S).
    """
    return gaussian_log_prob(z0, mu_q, log_sigma_q) - gaussian_log_prob(zk, mu_p, log_sigma_p), -log_det


def kl_beta(cfg: ModelConfig, step: int) -> float:
    """KL annealing factor at a training step: linear from 0 to 1 over `kl_warmup_steps`."""
    return 1.0 if cfg.kl_warmup_steps == 0 else min(1.0, step / cfg.kl_warmup_steps)


def _fused_terms(cfg: ModelConfig, fused: torch.Tensor, target: torch.Tensor,
                 mask: torch.Tensor | None) -> dict[str, torch.Tensor]:
    pos_weight = fused.new_tensor(cfg.pos_weight)
    return {"fused_seg": segmentation_loss(fused, target, pos_weight, cfg.focal_gamma, mask),
            "iou": soft_iou_loss(fused, target, mask)}


def tvb_losses(cfg: ModelConfig, step: int, *, posterior_logits: torch.Tensor, fused: torch.Tensor,
               target: torch.Tensor, mask: torch.Tensor | None, z0: torch.Tensor, zk: torch.Tensor,
               log_det: torch.Tensor, mu_q: torch.Tensor, log_sigma_q: torch.Tensor,
               mu_p: torch.Tensor, log_sigma_p: torch.Tensor) -> dict[str, torch.Tensor]:
    """Every TVB loss term (unweighted), `kl_estimate` (a diagnostic) and the weighted `total`."""
    terms = _fused_terms(cfg, fused, target, mask)
    terms["recon"] = segmentation_loss(posterior_logits, target, fused.new_tensor(cfg.pos_weight),
                                       cfg.focal_gamma, mask)
    if cfg.flow_steps == 0:
        terms["kl"] = gaussian_kl(mu_q, log_sigma_q, mu_p, log_sigma_p).mean()
        terms["jacobian"] = log_det.new_zeros(())
    else:
        kl, jac = kl_terms(z0, zk, log_det, mu_q, log_sigma_q, mu_p, log_sigma_p)
        terms["kl"], terms["jacobian"] = kl.mean(), jac.mean()
    kl_estimate = (terms["kl"] + terms["jacobian"]).detach()
    beta = kl_beta(cfg, step)
    if cfg.free_nats > 0 and kl_estimate < cfg.free_nats:
        beta = 0.0
    terms["total"] = (cfg.l1 * terms["recon"] + beta * (cfg.l2 * terms["kl"] + cfg.l3 * terms["jacobian"])
                      + cfg.fused_weight * terms["fused_seg"] + cfg.iou_weight * terms["iou"])
    terms["kl_estimate"] = kl_estimate
    return terms


def cvt_losses(cfg: ModelConfig, logits: torch.Tensor, target: torch.Tensor,
               mask: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """The baseline's terms on its single map (same segmentation and IoU losses as TVB's fused map)."""
    terms = _fused_terms(cfg, logits, target, mask)
    terms["total"] = cfg.fused_weight * terms["fused_seg"] + cfg.iou_weight * terms["iou"]
    return terms


def add_image_losses(cfg: ModelConfig, terms: dict[str, torch.Tensor], image: dict[str, torch.Tensor]) -> None:
    """Add the image head's terms (`CrossViewEncoder.image_losses`) to `terms` and, weighted, to its total."""
    if not image:
        return
    terms.update(image)
    terms["total"] = terms["total"] + cfg.image_depth_weight * image["image_depth"] \
        + cfg.image_class_weight * image["image_class"]
