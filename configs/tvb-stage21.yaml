# The twentieth stage's recipe again, from the shipped tvb.pt: the whole model 2000 steps more, with
# the spatial latent (one z per 2 m cell) and the KL weighted 1e-6, prior and posterior kept. The
# twenty-first stage ran it from the twentieth in seeds 33 and 34 and shipped their mean (soup21);
# the twenty-second and twenty-third ran it on data/v4 (the roundabout drawn twice as often), the
# twenty-fourth on data/v5 (three times), the twenty-fifth and twenty-sixth on data/v6 (the highway
# three times too), each in two seeds averaged. The twenty-seventh ran it on data/v7 (32 rainy
# highway episodes more) in seeds 45 and 46, the twenty-eighth on data/v8 (32 rainy roundabout and
# 32 rainy merge episodes more) in seeds 47 and 48, the twenty-ninth on data/v8 again in seeds 49
# and 50; the shipped tvb.pt is the twenty-ninth's mean averaged with its start, soup28
# (docs/model-card.md). The thirtieth ran it from that tvb.pt in seeds 51 and 52; its soup was not
# shipped (on test no better: the recipe has levelled off; configs/budget/ is the run from scratch
# tried instead). A next TVB stage would start here again, as configs/tvb-stage8.yaml served the
# eighth to nineteenth stages:
#
#   coperc train --config configs/tvb-stage21.yaml --data data/v8 --seed 53 --out runs/tvb-next-seed53   # and --seed 54
#   coperc average runs/tvb-next-seed53/best.pt runs/tvb-next-seed54/best.pt --out runs/tvb-next/best.pt
#   coperc average coperc/weights/tvb.pt runs/tvb-next/best.pt --out runs/tvb-next-soup/best.pt
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 33
threads: 1
vehicle_target: visible
