"""CFLOW's latent parts: prior p(z|x), posterior q(z|x,c), and a conditional planar flow.

Both latent nets are m residual blocks of 3x3 convs, global-average-pooled to the mean and log
standard deviation of a diagonal Gaussian. The prior's block outputs double as the encoder
path of the decoder (skip connections, see decoder.py). The flow transforms the posterior
sample only: z0 ~ q0(z|x,c), zK = f_K o ... o f_1(z0), with each planar step's u, w, b amortised
from x. At inference z is drawn from the prior and no flow runs.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coperc.models.backbone import BasicBlock

_LOG_2PI = math.log(2.0 * math.pi)


# --- diagonal Gaussians -------------------------------------------------------------------

def gaussian_sample(mu: torch.Tensor, log_sigma: torch.Tensor, samples: int,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Reparameterised draws: mu, log_sigma (B, D) -> (B, samples, D)."""
    eps = torch.randn((mu.shape[0], samples, mu.shape[1]), generator=generator,
                      dtype=mu.dtype, device=mu.device)
    return mu[:, None] + log_sigma.exp()[:, None] * eps


def gaussian_log_prob(z: torch.Tensor, mu: torch.Tensor, log_sigma: torch.Tensor) -> torch.Tensor:
    """log N(z; mu, diag sigma^2) summed over the last dim; z (B, S, D), mu, log_sigma (B, D) -> (B, S)."""
    mu, log_sigma = mu[:, None], log_sigma[:, None]
    return (-0.5 * ((z - mu) * torch.exp(-log_sigma)) ** 2 - log_sigma - 0.5 * _LOG_2PI).sum(-1)


def gaussian_kl(mu_q: torch.Tensor, log_sigma_q: torch.Tensor,
                mu_p: torch.Tensor, log_sigma_p: torch.Tensor) -> torch.Tensor:
    """Analytic KL(N(mu_q, sigma_q) || N(mu_p, sigma_p)) of diagonal Gaussians, (B, D) -> (B,)."""
    var_ratio = torch.exp(2.0 * (log_sigma_q - log_sigma_p))
    mean_term = ((mu_q - mu_p) * torch.exp(-log_sigma_p)) ** 2
    return 0.5 * (var_ratio + mean_term - 1.0 - 2.0 * (log_sigma_q - log_sigma_p)).sum(-1)


# --- prior and posterior nets ----------------------------------------------------------------

class LatentEncoder(nn.Module):
    """m residual blocks (block k > 0 halves the resolution), pooled to a diagonal Gaussian.

    spatial: no pooling; the last block's every cell gives its own D-dim Gaussian through the same
    linear layer, so the latent is h*w*D-dimensional, cell-major (cell 0's D values first). The
    layer's weights are the pooled version's: linear(mean of cells) = mean of linear(cell), so a
    pooled encoder's weights start a spatial one whose cells average to the pooled Gaussian's mean.
    """

    def __init__(self, in_channels: int, channels: Sequence[int], latent_dim: int, spatial: bool = False) -> None:
        super().__init__()
        self.spatial = spatial
        blocks, prev = [], in_channels
        for k, width in enumerate(channels):
            blocks.append(BasicBlock(prev, width, stride=1 if k == 0 else 2))
            prev = width
        self.blocks = nn.ModuleList(blocks)
        self.to_gaussian = nn.Linear(prev, 2 * latent_dim)
        # start at N(0, I) for prior and posterior alike, so the KL starts at zero
        nn.init.zeros_(self.to_gaussian.weight)
        nn.init.zeros_(self.to_gaussian.bias)

    def forward(self, x: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """x (B, Cin, h, w) -> (block outputs fine to coarse, mu, log_sigma), each (B, D), spatial (B, h'*w'*D)."""
        features = []
        for block in self.blocks:
            x = block(x)
            features.append(x)
        pooled = x.flatten(2).transpose(1, 2) if self.spatial else x.mean(dim=(2, 3))  # (B, h'w', C) or (B, C)
        mu, log_sigma = self.to_gaussian(pooled).chunk(2, dim=-1)
        return features, mu.flatten(1), log_sigma.flatten(1)


# --- planar flow ----------------------------------------------------------------------------

def planar_reparameterise(u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """u_hat = u + (m(w.u) - w.u) w / |w|^2 with m(a) = -1 + softplus(a), so w.u_hat = m(w.u) > -1.

    That makes the planar map invertible (Rezende & Mohamed 2015, appendix A). (..., D) -> (..., D).
    """
    wu = (w * u).sum(-1, keepdim=True)
    ww = (w * w).sum(-1, keepdim=True).clamp_min(1e-12)  # w = 0 is a degenerate step; avoid 0/0
    return u + (F.softplus(wu) - 1.0 - wu) * w / ww


def planar_step(z: torch.Tensor, u: torch.Tensor, w: torch.Tensor, b: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """One planar step f(z) = z + u_hat tanh(w.z + b) and its log|det df/dz|.

    z (B, S, D); u, w (B, D); b (B, 1). log|det| = log|1 + h'(w.z + b) w.u_hat| with h' = 1 - tanh^2;
    since w.u_hat = -1 + softplus(w.u), the determinant is written as
    tanh^2 + (1 - tanh^2) softplus(w.u), a sum of non-negative terms with no cancellation near -1.
    Returns (f(z) (B, S, D), log|det| (B, S)).
    """
    u_hat = planar_reparameterise(u, w)[:, None]
    w, b = w[:, None], b[:, None]
    t = torch.tanh((w * z).sum(-1, keepdim=True) + b)                      # (B, S, 1)
    soft = F.softplus((w * u[:, None]).sum(-1, keepdim=True))              # 1 + w.u_hat
    det = t * t + (1.0 - t * t) * soft
    return z + u_hat * t, torch.log(det).squeeze(-1)


class ConditionalPlanarFlow(nn.Module):
    """K planar steps whose u, w, b are amortised from a pooled BEV feature (conditioned on x).

    Each step's parameters are a learned base plus a linear function of the condition: the base
    keeps |w| away from zero at the start (u_hat divides by |w|^2) while x modulates every step.
    """

    def __init__(self, latent_dim: int, steps: int, cond_dim: int) -> None:
        super().__init__()
        self.latent_dim, self.steps = latent_dim, steps
        per_step = 2 * latent_dim + 1
        self.base = nn.Parameter(torch.cat([torch.zeros(steps, latent_dim),
                                            torch.randn(steps, latent_dim) / math.sqrt(latent_dim),
                                            torch.zeros(steps, 1)], dim=1))
        with warnings.catch_warnings():
            # K = 0 (the flow-free ablation) gives a zero-size layer, whose init torch calls a no-op
            warnings.filterwarnings("ignore", "Initializing zero-element tensors is a no-op")
            self.amortise = nn.Linear(cond_dim, steps * per_step)
            nn.init.normal_(self.amortise.weight, std=0.01)
            nn.init.zeros_(self.amortise.bias)

    def forward(self, z0: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z0 (B, S, P*D), cond (B, Cc) -> (zK (B, S, P*D), sum_k log|det J_k| (B, S)). K = 0 is the identity.

        P > 1 is a spatial latent, cell-major: every cell's D values go through the same steps, and
        the log-determinants of the cells add up (the map is block-diagonal over cells).
        """
        b, s, total = z0.shape
        params = self.base + self.amortise(cond).view(b, self.steps, 2 * self.latent_dim + 1)
        z = z0.reshape(b, s * (total // self.latent_dim), self.latent_dim)
        log_det = z.new_zeros(z.shape[:2])
        for k in range(self.steps):
            u, w, bias = params[:, k].split([self.latent_dim, self.latent_dim, 1], dim=-1)
            z, ld = planar_step(z, u, w, bias)
            log_det = log_det + ld
        return z.view(b, s, total), log_det.view(b, s, -1).sum(-1)
