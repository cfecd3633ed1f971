# Fifth stage of TVB with the paper's per-cell latent head and per-candidate BAF: the control of
# configs/tvb-stage5-coarse.yaml (the same run, data, steps and seed; only the head and BAF differ).
# The encoder stays as shipped.
#
#   coperc train --config configs/tvb-stage5.yaml --data data/v3 --out runs/tvb-s5
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  latent_stride: 1            # the paper's per-cell head and per-candidate BAF, as this stage was trained
  baf_per_candidate: true
  kl_warmup_steps: 0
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
