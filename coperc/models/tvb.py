"""TVB: cross-view encoder -> CFLOW (prior, posterior, flow, decoder, latent head) -> N candidates -> fusion.

Per frame the encoder, the prior net, the decoder and the fusion run once; only the latent head
runs per sample, batched over the N samples. In training (targets in the batch) the posterior
net and the flow run once more on the posterior path, which reuses the same decoder features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coperc.models.baf import BevAttentionFusion, CandidateMean
from coperc.models.cflow import ConditionalPlanarFlow, LatentEncoder, gaussian_sample
from coperc.models.config import NUM_CLASSES, ModelConfig
from coperc.models.decoder import BevDecoder
from coperc.models.encoder import CrossViewEncoder
from coperc.models.head import CoarseLatentHead, LatentHead
from coperc.models.losses import add_image_losses, tvb_losses


def spread(probs: torch.Tensor) -> torch.Tensor:
    """Per-cell, per-class standard deviation of the candidates' probabilities, (B, N, 3, H, W) -> (B, 3, H, W).

    Written as sqrt(E[d^2] - E[d]^2) of the differences d to the first candidate, with both sums
    accumulated one candidate at a time: each candidate is read from memory once, while it is in
    cache for both, and no (N, 3, H, W) temporary is made (a norm over the sample axis is ten
    times slower on CPU, torch.var_mean twenty times). The shift keeps the difference of the two
    sums from cancelling: candidates that agree give exactly 0, not float noise of about 1e-4.
    """
    stack = probs.flatten(2)                                          # (B, N, 3HW)
    first = stack[:, 0]
    total, total_sq = torch.zeros_like(first), torch.zeros_like(first)
    # without autograd, one buffer serves every difference (a fresh tensor each costs twice the time)
    buffer = None if torch.is_grad_enabled() and probs.requires_grad else torch.empty_like(first)
    for n in range(1, stack.shape[1]):
        diff = stack[:, n] - first if buffer is None else torch.sub(stack[:, n], first, out=buffer)
        total.add_(diff)
        total_sq.addcmul_(diff, diff)
    n = stack.shape[1]
    variance = total_sq / n - (total / n).square()
    return variance.clamp_min(0.0).sqrt().view(probs.shape[:1] + probs.shape[2:])


class TVB(nn.Module):
    """The TVB model, composed from its parts (build it with `TVB.from_config`)."""

    kind = "tvb"

    def __init__(self, config: ModelConfig, encoder: CrossViewEncoder, prior: LatentEncoder,
                 posterior: LatentEncoder, flow: ConditionalPlanarFlow, decoder: BevDecoder,
                 head: LatentHead | CoarseLatentHead, fusion: nn.Module) -> None:
        super().__init__()
        self.config = config
        self.encoder, self.prior, self.posterior, self.flow = encoder, prior, posterior, flow
        self.decoder, self.head, self.fusion = decoder, head, fusion

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> TVB:
        """Build every part a ModelConfig describes."""
        dim, chans = cfg.embed_dim, cfg.latent_channels
        # the posterior sees c = target - 0.5 folded losslessly onto the query grid (pixel_unshuffle)
        posterior_in = dim + NUM_CLASSES * cfg.query_stride ** 2
        decoder = (BevDecoder(chans[-1], chans[-2::-1], chans[-2::-1] + cfg.decoder_channels, cfg.context_dilations)
                   if cfg.decoder_over_prior else BevDecoder(dim, (), cfg.decoder_channels, cfg.context_dilations))
        return cls(cfg,
                   CrossViewEncoder.from_config(cfg),
                   LatentEncoder(dim, chans, cfg.latent_dim, cfg.spatial_latent),
                   LatentEncoder(posterior_in, chans, cfg.latent_dim, cfg.spatial_latent),
                   ConditionalPlanarFlow(cfg.latent_dim, cfg.flow_steps, dim),
                   decoder,
                   (LatentHead(decoder.out_channels, cfg.latent_dim, cfg.head_channels, cfg.head_layers)
                    if cfg.latent_stride == 1 else
                    CoarseLatentHead(decoder.out_channels, cfg.latent_dim, cfg.head_channels, cfg.head_layers,
                                     cfg.latent_stride, (cfg.bev_height, cfg.bev_width))),
                   (BevAttentionFusion(cfg.baf_hidden, cfg.baf_kernel, cfg.baf_per_candidate) if cfg.use_baf
                    else CandidateMean()))

    def forward(self, batch: dict[str, torch.Tensor], samples: int | None = None, step: int = 0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor | dict[str, torch.Tensor]]:
        """Sample N candidates from the prior and fuse them; with targets, also every loss term.

        batch: "images" (B, Ncam, 3, H, W) in [0, 1], "intrinsics" (B, Ncam, 3, 3), "cam_to_ego"
        (B, Ncam, 4, 4); optionally "bev" (B, 3, Hb, Wb) targets and "visibility" (B, Hb, Wb).
        samples: N (default: `train_samples` in train mode, `samples` in eval mode).
        step: training step, for KL annealing. generator: seeds the latent draws.
        Returns "candidates" (B, N, 3, Hb, Wb) logits, "fused" (B, 3, Hb, Wb) logits, "uncertainty"
        (B, 3, Hb, Wb) the std of the candidates' probabilities; with "bev" also "posterior"
        (B, 1, 3, Hb, Wb) logits decoded from the posterior sample and "losses" (see losses.py).
        """
        x, image_features = self.encoder(batch["images"], batch["intrinsics"], batch["cam_to_ego"],
                                         return_image_features=True)
        out = self.decode(x, batch, samples, step, generator)
        if "losses" in out:
            add_image_losses(self.config, out["losses"], self.encoder.image_losses(image_features, batch))
        return out

    def _as_map(self, z: torch.Tensor, coarsest: torch.Tensor) -> torch.Tensor:
        """z as the head takes it: as drawn (B, N, D) for one latent per scene; a spatial latent's draws
        (B, N, h*w*D) viewed as the map (B, N, h, w, D) on the grid of the latent nets' last block."""
        if not self.config.spatial_latent:
            return z
        return z.view(z.shape[0], z.shape[1], *coarsest.shape[-2:], self.config.latent_dim)

    def decode(self, x: torch.Tensor, batch: dict[str, torch.Tensor], samples: int | None = None, step: int = 0,
               generator: torch.Generator | None = None, uncertainty: bool = True
               ) -> dict[str, torch.Tensor | dict[str, torch.Tensor]]:
        """Everything after the encoder: BEV features x (B, C, h, w) on `config.query_grid` -> `forward`'s outputs.

        batch is read only for the optional targets "bev" and "visibility"; CooperativeTVB calls
        this on the fused features of several agents. uncertainty False leaves out "uncertainty"
        (the spread costs a pass over every candidate, which the run's vehicles and fusion skip).
        """
        cfg = self.config
        n = samples or (cfg.train_samples if self.training else cfg.samples)
        prior_features, mu_p, log_sigma_p = self.prior(x)
        features = (self.decoder(prior_features[-1], prior_features[-2::-1]) if cfg.decoder_over_prior
                    else self.decoder(x))
        z = gaussian_sample(mu_p, log_sigma_p, n, generator)
        candidates = self.head(features, self._as_map(z, prior_features[-1]))
        probs = torch.sigmoid(candidates)
        fused = self.fusion(probs)
        out: dict[str, torch.Tensor | dict[str, torch.Tensor]] = {"candidates": candidates, "fused": fused}
        if uncertainty:
            out["uncertainty"] = spread(probs)
        if "bev" not in batch:
            return out

        target = batch["bev"]
        c = F.pixel_unshuffle(target - 0.5, cfg.query_stride)
        _, mu_q, log_sigma_q = self.posterior(torch.cat([x, c], dim=1))
        z0 = gaussian_sample(mu_q, log_sigma_q, 1, generator)
        zk, log_det = self.flow(z0, x.mean(dim=(2, 3)))
        out["posterior"] = self.head(features, self._as_map(zk, prior_features[-1]))
        out["losses"] = tvb_losses(
            cfg, step, posterior_logits=out["posterior"], fused=fused, target=target,
            mask=batch["visibility"] if cfg.use_visibility else None, z0=z0, zk=zk, log_det=log_det,
            mu_q=mu_q, log_sigma_q=log_sigma_q, mu_p=mu_p, log_sigma_p=log_sigma_p)
        return out
