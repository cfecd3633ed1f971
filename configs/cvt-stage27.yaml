# The shipped CVT baseline trained more on TVB's latest data, so that "TVB ahead of CVT" is judged
# on budgets closer to equal. Up to the tenth stage the two had seen as many samples; TVB's chain
# then ran on data/v4 to data/v6 (the roundabout and the highway drawn three times as often) and
# CVT's did not. This runs cvt.pt 6000 steps more at batch 8 (48 000 samples, as many as six TVB
# stages of 2000 steps at batch 4) on data/v6, in two seeds; their mean is the shipped cvt.pt
# (docs/model-card.md, "CVT on TVB's latest data"). A next CVT stage can run this config again from it.
#
#   coperc train --config configs/cvt-stage27.yaml --data data/v6 --seed 7 --out runs/cvt-s27-seed7   # and --seed 8
#   coperc average runs/cvt-s27-seed7/best.pt runs/cvt-s27-seed8/best.pt --out runs/cvt-s27/best.pt
kind: cvt
preset: cvt
model: {}
init_from: coperc/weights/cvt.pt
steps: 6000
batch_size: 8
lr: 0.0005
warmup_steps: 50
val_every: 1000
val_limit: 0
val_samples: 4
seed: 7
threads: 1
vehicle_target: visible
