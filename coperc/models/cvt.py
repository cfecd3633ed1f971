"""The deterministic CVT baseline: the same cross-view encoder, an up-sampling decoder, a plain head."""

from __future__ import annotations

import torch
from torch import nn

from coperc.models.config import ModelConfig
from coperc.models.decoder import BevDecoder
from coperc.models.encoder import CrossViewEncoder
from coperc.models.head import PlainHead
from coperc.models.losses import add_image_losses, cvt_losses


class CVT(nn.Module):
    """Cross-view transformer baseline, composed from its parts (build it with `CVT.from_config`)."""

    kind = "cvt"

    def __init__(self, config: ModelConfig, encoder: CrossViewEncoder, decoder: BevDecoder, head: PlainHead) -> None:
        super().__init__()
        self.config = config
        self.encoder, self.decoder, self.head = encoder, decoder, head

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> CVT:
        """Build every part a ModelConfig describes (latent, flow and BAF settings are not used)."""
        decoder = BevDecoder(cfg.embed_dim, (), cfg.decoder_channels, cfg.context_dilations)
        return cls(cfg, CrossViewEncoder.from_config(cfg), decoder, PlainHead(decoder.out_channels, cfg.head_channels))

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | dict[str, torch.Tensor]]:
        """Same batch and outputs as TVB with one candidate: "candidates" (B, 1, 3, Hb, Wb) logits,
        "fused" (B, 3, Hb, Wb) logits, "uncertainty" (zeros: one candidate has no spread), and
        "losses" when the batch holds "bev" targets."""
        x, image_features = self.encoder(batch["images"], batch["intrinsics"], batch["cam_to_ego"],
                                         return_image_features=True)
        logits = self.head(self.decoder(x))
        out: dict[str, torch.Tensor | dict[str, torch.Tensor]] = {
            "candidates": logits[:, None], "fused": logits, "uncertainty": torch.zeros_like(logits)}
        if "bev" in batch:
            mask = batch["visibility"] if self.config.use_visibility else None
            out["losses"] = cvt_losses(self.config, logits, batch["bev"], mask)
            add_image_losses(self.config, out["losses"], self.encoder.image_losses(image_features, batch))
        return out
