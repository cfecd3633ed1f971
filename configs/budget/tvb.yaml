# A single run from scratch, to see how much of the shipped chain's 26 CPU-hours the recipe needs.
# Run to its end on 2026-12-24 (219.9 min of training): behind the chain's soup29 on 7 of 12 validate
# class-splits, so not shipped (docs/model-card.md); configs/budget/tvb-long.yaml runs it longer.
# The shipped tvb.pt is the end of a chain of thirty stages, each 2000 steps from the one before,
# its architecture and data changed along the way (docs/model-card.md, "Training"). This run has
# the final architecture and the final data from step 0, and one learning-rate schedule: the
# shipped TVB's model config (configs/tvb-stage21.yaml's overrides of the preset), from fresh
# weights, 20 000 steps of batch 4 (about 3 CPU-hours at the 1.6 to 1.9 steps/s of one thread),
# lr 2e-3 as the chain's first stage, cosine to a tenth. With configs/budget/cvt.yaml (the same
# budget for the CVT), the four cooperative TVBs and the data, the recipe would be about 8
# CPU-hours. Resumable:
#
#   coperc train --config configs/budget/tvb.yaml --data data/v8 --out runs/budget-tvb            # then --resume
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
steps: 20000
batch_size: 4
lr: 0.002
warmup_steps: 300
val_every: 1000
val_limit: 0
val_samples: 4
seed: 61
threads: 1
vehicle_target: visible
