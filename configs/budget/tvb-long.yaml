# configs/budget/tvb.yaml's run, 8000 steps longer: its schedule stretched from 20 000 to 28 000
# steps, so at step 20 000 the learning rate rises from 2e-4 to about 5.5e-4 and decays again to a
# tenth. Resumed from that run's last.pt in two seeds, side by side on one thread each, 85 and 86 min
# of training; their two best.pt (step 28 000) averaged are checkpoints/budget-tvb.pt
# (docs/model-card.md, "A single run from scratch"). Not shipped: against the chain's soup29 it is
# ahead on 6 of the 12 validate class-splits, but behind on the intersection's lanes by 0.049.
#
#   coperc train --config configs/budget/tvb.yaml --data data/v8 --out runs/budget-tvb       # first
#   mkdir runs/budget-tvb-long runs/budget-tvb-long2
#   cp runs/budget-tvb/{last.pt,log.jsonl} runs/budget-tvb-long/ && cp runs/budget-tvb/{last.pt,log.jsonl} runs/budget-tvb-long2/
#   coperc train --config configs/budget/tvb-long.yaml --data data/v8 --out runs/budget-tvb-long --resume
#   coperc train --config configs/budget/tvb-long.yaml --data data/v8 --out runs/budget-tvb-long2 --resume --seed 62
#   coperc average runs/budget-tvb-long/best.pt runs/budget-tvb-long2/best.pt --out runs/budget-tvb-long-soup.pt
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
steps: 28000
batch_size: 4
lr: 0.002
warmup_steps: 300
val_every: 1000
val_limit: 0
val_samples: 4
seed: 61
threads: 1
vehicle_target: visible
