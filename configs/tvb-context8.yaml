# A fourth decoder context block (dilation 8) on the shipped TVB, trained with the next stage's
# recipe (configs/tvb-stage21.yaml, whose run without the block is this one's control). TVB's
# query cells are 2 m, CVT's 4 m, and both decoders start with the same three context blocks
# (dilations 1, 2, 4), so what a query cell sees before the up-blocks spans 15 cells: 30 m for
# TVB, 60 m for CVT on a 64 m grid. TVB trails CVT on drivable area and lanes, most in rain and
# at night, where a wider view of the road helps most. The block at dilation 8 widens TVB's to 31
# cells, 62 m. It starts as the identity (decoder.py, ContextBlock), so step 0 is the shipped TVB.
# Result, seeds 49 and 50 from soup28 on data/v8, each paired with its control on the 16-episode
# validate splits (docs/model-card.md, "Twenty-ninth stage"): no difference that both seeds
# agree on, but for the highway's drivable area and lanes (+0.001 to +0.003); the seeds' mean
# averaged with soup28 was behind the control's on 5 of the 12 class-splits, by at most 0.003,
# and ahead on none. The roundabout's drivable area at night in rain, 0.048 behind CVT, moved
# by +0.003. A wider view is not what TVB lacks there; not shipped.
#
#   coperc train --config configs/tvb-context8.yaml --data data/v8 --seed 49 --out runs/tvb-c8-seed49   # and --seed 50
#   coperc train --config configs/tvb-stage21.yaml --data data/v8 --seed 49 --out runs/tvb-next-seed49   # the control
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
  context_dilations: [1, 2, 4, 8]
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 49
threads: 1
vehicle_target: visible
