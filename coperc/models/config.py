"""ModelConfig: every knob of the TVB model and the CVT baseline, in one frozen dataclass.

The dataclass defaults are the CPU-sized TVB (4 cameras of 96x128, BEV 128x128 at 0.5 m,
about 1 M parameters). `PRESETS` names the configurations the rest of coperc picks from,
among them the paper-sized OPV2V ones (ResNet-34 layout, 256x256 at 0.390625 m, 512x512
images). Every ablation of the paper is a field here, not a code path: no L_r is `l1=0`, no KL
is `l2=l3=0`, no flow is `flow_steps=0`, BAF vs plain mean is `use_baf`, N is `samples`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from coperc.geometry import BevGrid
from coperc.validate import expected, fits_type

NUM_CLASSES = 3  # channel order: 0 vehicle, 1 drivable area, 2 lane
BACKBONE_STRIDES = (4, 8, 16, 32)  # the scales backbone.ResNetBackbone returns


def _is_power_of_two(n: int) -> bool:
    return n >= 1 and (n & (n - 1)) == 0


@dataclass(frozen=True)
class ModelConfig:
    """Architecture, sampling and loss settings shared by TVB and the CVT baseline."""

    # --- BEV grid (must match the dataset's targets) -------------------------------------
    bev_height: int = 128          # grid rows (forward axis), OPV2V: 256
    bev_width: int = 128           # grid columns (lateral axis), OPV2V: 256
    bev_resolution: float = 0.5    # metres per cell, OPV2V: 0.390625

    # --- image backbone: a basic-block ResNet, features at strides 8/16/32 ---------------
    backbone_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # stages at strides 4, 8, 16, 32
    backbone_blocks: tuple[int, int, int, int] = (1, 1, 1, 1)       # (3, 4, 6, 3) is ResNet-34's layout

    # --- cross-view encoder ---------------------------------------------------------------
    embed_dim: int = 64            # BEV feature channels C (paper: 128)
    heads: int = 4                 # attention heads; embed_dim / heads channels each
    mlp_ratio: int = 2             # hidden width of the attention MLP, in multiples of embed_dim
    attend_strides: tuple[int, ...] = (8, 16, 32)  # backbone scales the BEV query attends to, in order
                                   # (4, 8, 16, 32 available)
    neck_strides: tuple[int, ...] = ()  # backbone scales merged into one map at the finest of them
                                   # (backbone.FeatureMerge, embed_dim channels) before attention; then
                                   # attend_strides must be that finest stride alone. () = no neck.
    geometric_prior: bool = False  # True: each query attends only to the features where its pillar
                                   # projects in each camera (attention.py); False: CVT's dense attention,
                                   # the geometry learned from data. False keeps older checkpoints loading.
    pillar_heights: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5)  # metres above the ground of a query cell's
                                   # points, with geometric_prior (cameras sit at 1.7 m, cars are ~1.5 m)
    global_strides: tuple[int, ...] = ()  # backbone strides (16, 32 are cheap) at which a dense CVT layer
                                   # follows the others: every query cell sees every camera's tokens at
                                   # that scale, context that the geometric prior's pillar alone does not
                                   # give. Each is a residual that starts at zero (attention.py), so it
                                   # can be added to a trained model. () = none
    query_stride: int = 4          # BEV grid cells per query cell (power of two). TVB uses a finer
                                   # query than CVT: paper 128x128 query for a 256 grid (2) vs CVT's 1/8.
    attention_chunk: int = 4096    # queries per attention chunk: bounds the (chunk x cameras x keys)
                                   # logits in memory at OPV2V sizes; larger than the query = one pass

    # --- decoder: bilinear x2 up-blocks from the query resolution to the BEV grid ---------
    decoder_channels: tuple[int, ...] = (32, 16)  # one entry per x2 step: log2(query_stride) entries
    decoder_over_prior: bool = True  # TVB: True, the paper's U-Net, climbing from the prior net's coarsest
                                   # block with its finer blocks as skips, then decoder_channels; False,
                                   # decoder_channels straight from x, as the CVT baseline's decoder
                                   # (the prior net then only gives the latent). An ablation.
    context_dilations: tuple[int, ...] = ()  # one dilated residual block per entry on the decoder's input, at
                                   # its resolution (the query grid; with decoder_over_prior, the prior
                                   # net's coarsest block), before the up-blocks (decoder.py, ContextBlock):
                                   # (1, 2, 4) widens what an input cell sees by 7 cells each way. () = none

    # --- CFLOW: prior p(z|x), posterior q(z|x,c), planar flow, latent-injection head -------
    latent_channels: tuple[int, ...] = (32, 48, 64, 64)  # m = len(...) residual blocks per latent net
                                   # (paper m=4); block k > 0 halves the resolution, and the decoder
                                   # climbs back up through them with skip connections
    latent_dim: int = 6            # z dimension (paper: 6), per latent cell with spatial_latent
    spatial_latent: bool = False   # False: one z for the whole scene, the latent nets' last block pooled
                                   # (the paper, Probabilistic U-Net). True: one z per cell of that block
                                   # (4x4 cells of 16 m with the defaults), the same layers applied per
                                   # cell, so a scene's candidates can differ in one place and agree in
                                   # another; the flow acts on each cell's z alike (cflow.py)
    flow_steps: int = 4            # K planar steps on the posterior sample, 0..8 (paper: 4; 0 = no flow)
    head_channels: int = 16        # width of the per-sample 1x1 head ("fcomb")
    head_layers: int = 1           # hidden 1x1 conv layers after the latent injection, before the logits
    latent_stride: int = 1         # 1: the paper's head, z injected at every BEV cell (its per-sample
                                   # cost is most of TVB's on a CPU); s > 1 (a power of two): mean logits
                                   # on every cell once, plus z's residual on an s-times coarser grid
                                   # upsampled bilinearly (head.py, CoarseLatentHead)

    # --- sampling and fusion --------------------------------------------------------------
    samples: int = 30              # N candidates at inference (paper: 30)
    train_samples: int = 4         # N candidates fused by BAF during training (cheap: head only)
    use_baf: bool = True           # False: the fused map is the plain mean of candidate probabilities
    baf_hidden: int = 16           # hidden width of BAF's per-candidate scoring MLP
    baf_kernel: int = 3            # kernel of BAF's spatial-attention conv and of its final conv
    baf_per_candidate: bool = True  # True: BAF's spatial attention on every candidate (paper Eq. 13);
                                   # False: once, on the weighted mean (cheap per candidate; baf.py)

    # --- losses (see losses.py) ------------------------------------------------------------
    l1: float = 1.0                # L_r: reconstruction of the target from the posterior sample
    l2: float = 1.0                # L_KL: log q0(z0) - log p(zK|x) (analytic KL when flow_steps = 0)
    l3: float = 1.0                # L_J: -sum_k log|det J_k| of the flow; l2 == l3 makes l2*L_KL + l3*L_J
                                   # the exact single-sample KL(q||p) estimate
    iou_weight: float = 1.0        # soft IoU loss on the fused map (paper Eq. 14)
    fused_weight: float = 1.0      # focal/weighted BCE on the fused map (CVT: on its only output)
    pos_weight: tuple[float, float, float] = (4.0, 1.0, 4.0)  # BCE weight on positives per class:
                                   # vehicles and lanes cover few cells
    focal_gamma: float = 2.0       # focal exponent; 0 gives plain per-class weighted BCE
    use_visibility: bool = False   # True: cells with visibility 0 do not count in the segmentation losses
    kl_warmup_steps: int = 0       # linear ramp of the KL and L_J weights from 0 over this many steps
    image_depth_weight: float = 0.0  # L1 on per-pixel log-depth of the camera features (image_head.py);
                                   # needs `coperc dataset --aux-labels` data; 0 = not built
    image_class_weight: float = 0.0  # cross-entropy on per-pixel class (other, road, lane, vehicle, building)
    free_nats: float = 0.0         # the KL part of the loss has no gradient while the batch's KL
                                   # estimate is below this many nats (free bits on the whole latent)

    def __post_init__(self) -> None:
        def bad(field: str, what: str) -> ValueError:
            return ValueError(expected(f"ModelConfig.{field}", what, getattr(self, field)))

        for f in dataclasses.fields(self):   # each field's type first, so that a wrong one is named
            if not fits_type(getattr(self, f.name), f.default):
                raise bad(f.name, type(f.default).__name__)

        for name in ("bev_height", "bev_width", "embed_dim", "heads", "mlp_ratio", "latent_dim",
                     "head_channels", "samples", "train_samples", "baf_hidden", "attention_chunk"):
            if getattr(self, name) < 1:
                raise bad(name, "at least 1")
        if self.bev_resolution <= 0:
            raise bad("bev_resolution", "a value > 0")
        if self.embed_dim % self.heads:
            raise bad("embed_dim", f"a multiple of heads={self.heads}")
        if not _is_power_of_two(self.query_stride) or self.query_stride < 2:
            raise bad("query_stride", "a power of two >= 2")
        if self.bev_height % self.query_stride or self.bev_width % self.query_stride:
            raise bad("query_stride", f"a divisor of the grid {self.bev_height}x{self.bev_width}")
        if len(self.decoder_channels) != int(math.log2(self.query_stride)):
            raise bad("decoder_channels", f"log2(query_stride)={int(math.log2(self.query_stride))} entries")
        if not self.attend_strides or any(s not in BACKBONE_STRIDES for s in self.attend_strides):
            raise bad("attend_strides", "entries among the backbone strides 4, 8, 16, 32")
        if self.neck_strides and (any(s not in BACKBONE_STRIDES for s in self.neck_strides)
                                  or tuple(self.attend_strides) != (min(self.neck_strides),)):
            raise bad("neck_strides", "entries among 4, 8, 16, 32, with attend_strides (the finest of them,) "
                      "since the layer attends to the merged map")
        if any(s not in BACKBONE_STRIDES for s in self.global_strides):
            raise bad("global_strides", "entries among the backbone strides 4, 8, 16, 32")
        if not self.pillar_heights or any(not -5.0 <= z <= 20.0 for z in self.pillar_heights):
            raise bad("pillar_heights", "at least one height, each in [-5, 20] metres")
        if len(self.backbone_widths) != 4 or len(self.backbone_blocks) != 4 or min(self.backbone_blocks) < 1:
            raise bad("backbone_blocks", "4 entries in backbone_widths and in backbone_blocks, blocks >= 1")
        if not self.latent_channels:
            raise bad("latent_channels", "at least one residual block")
        down = 2 ** (len(self.latent_channels) - 1)
        if (self.bev_height // self.query_stride) % down or (self.bev_width // self.query_stride) % down:
            raise bad("latent_channels", f"blocks that keep the query grid whole ({len(self.latent_channels)} "
                      f"blocks halve it {len(self.latent_channels) - 1} times)")
        if not 0 <= self.flow_steps <= 8:
            raise bad("flow_steps", "a value in [0, 8]")
        if self.head_layers < 0:
            raise bad("head_layers", "at least 0")
        if not _is_power_of_two(self.latent_stride) or self.bev_height % self.latent_stride \
                or self.bev_width % self.latent_stride:
            raise bad("latent_stride", f"a power of two dividing the grid {self.bev_height}x{self.bev_width}")
        if self.baf_kernel < 1 or self.baf_kernel % 2 == 0:
            raise bad("baf_kernel", "an odd number >= 1")
        if any(d < 1 for d in self.context_dilations):
            raise bad("context_dilations", "dilations >= 1")
        if len(self.pos_weight) != NUM_CLASSES:
            raise bad("pos_weight", f"{NUM_CLASSES} entries")
        for name in ("l1", "l2", "l3", "iou_weight", "fused_weight", "focal_gamma", "free_nats",
                     "kl_warmup_steps", "image_depth_weight", "image_class_weight"):
            if getattr(self, name) < 0:
                raise bad(name, "at least 0")

    # --- derived geometry -----------------------------------------------------------------
    @property
    def grid(self) -> BevGrid:
        """The output BEV grid."""
        return BevGrid(self.bev_height, self.bev_width, self.bev_resolution)

    @property
    def query_grid(self) -> BevGrid:
        """The coarser grid of BEV queries, covering the same area as `grid`."""
        s = self.query_stride
        return BevGrid(self.bev_height // s, self.bev_width // s, self.bev_resolution * s)

    # --- (de)serialisation for checkpoints --------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists) that torch.save stores and weights_only loading accepts."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError naming them, missing keys take defaults."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


# Named configurations. "tvb"/"cvt" are the CPU defaults, with the geometric prior: the backbone's
# strides 4, 8 and 16 merged at stride 4, one projected cross-view layer; "tvb" decodes x with
# CVT's decoder (with the paper's U-Net over the prior net its vehicles did not learn), and its latent
# acts on the query grid with BAF attending once (on a CPU the paper's per-cell head and per-candidate
# attention made N = 30 cost twice N = 1). Both decoders start with three dilated context blocks
# (TVB's 4x finer query saw too little of the road around each cell: drivable area and lanes
# gained; CVT has them too, so that the baseline decodes as TVB does).
# The OPV2V ones follow the paper (ResNet-34 layout, 128-channel BEV query at half the 256 grid for
# TVB, 1/8 for CVT; per-cell head, BAF per candidate).
GEOMETRIC: dict[str, Any] = {"geometric_prior": True, "neck_strides": (4, 8, 16), "attend_strides": (4,)}
PRESETS: dict[str, ModelConfig] = {
    "tvb": ModelConfig(**GEOMETRIC, decoder_over_prior=False, latent_stride=4, baf_per_candidate=False,
                       context_dilations=(1, 2, 4)),
    "cvt": ModelConfig(query_stride=8, decoder_channels=(32, 32, 16), **GEOMETRIC, context_dilations=(1, 2, 4)),
    # the paper's plain recipe: CVT's dense attention, the camera geometry learned from data
    "tvb-dense": ModelConfig(),
    "cvt-dense": ModelConfig(query_stride=8, decoder_channels=(32, 32, 16)),
    "tvb-opv2v": ModelConfig(
        bev_height=256, bev_width=256, bev_resolution=0.390625,
        backbone_widths=(64, 128, 256, 512), backbone_blocks=(3, 4, 6, 3),
        embed_dim=128, query_stride=2, attention_chunk=2048, decoder_channels=(64,),
        latent_channels=(128, 128, 128, 128), head_channels=32, train_samples=8),
    "cvt-opv2v": ModelConfig(
        bev_height=256, bev_width=256, bev_resolution=0.390625,
        backbone_widths=(64, 128, 256, 512), backbone_blocks=(3, 4, 6, 3),
        embed_dim=128, query_stride=8, decoder_channels=(128, 64, 64)),
}
