# Fifth stage of TVB, with the latent acting on a coarse grid: the shipped (fourth-stage) weights
# with their per-cell head become the mean part of a CoarseLatentHead whose residual, on the query
# grid (latent_stride 4: 2 m cells), starts at zero; BAF's spatial attention runs once on the fused
# mean. Both make the N = 30 candidates nearly as cheap as one (docs/benchmarks.md). The encoder
# stays as shipped, so the BEV features the cooperative models fuse do not change.
# Its control is configs/tvb-stage5.yaml: the same run with the paper's per-cell head and BAF.
#
#   coperc train --config configs/tvb-stage5-coarse.yaml --data data/v3 --out runs/tvb-s5-coarse
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  kl_warmup_steps: 0
  latent_stride: 4
  baf_per_candidate: false
init_from: coperc/weights/tvb.pt
freeze: [encoder]
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 1
threads: 1
vehicle_target: visible
