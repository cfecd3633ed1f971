# Second stage of the shipped TVB (coperc/weights/tvb.pt): the first stage (configs/tvb.yaml on
# data/big) never saw rain on the intersection, so this one continues it on data/v2, which adds
# many short episodes of every scenario, half of them rainy (docs/model-card.md, "Data"). Same
# model; a lower learning rate, no KL warm-up (the latent is already trained).
#
#   coperc train --config configs/tvb-finetune.yaml --data data/v2 --out runs/tvb-ft
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  latent_stride: 1            # the paper's per-cell head and per-candidate BAF, as this stage was trained
  baf_per_candidate: true
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
steps: 1500
batch_size: 4
lr: 0.001
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
