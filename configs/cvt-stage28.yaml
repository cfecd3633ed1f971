# The CVT baseline given the data TVB's twenty-seventh stage had: cvt.pt 1000 steps more at batch 8
# (8000 samples, as many as one TVB stage of 2000 steps at batch 4) on data/v7, which is data/v6
# plus 32 rainy highway episodes. Two seeds; their mean averaged with the start was the shipped
# cvt.pt until the next stage (docs/model-card.md, "CVT on the rainy highway too"):
#
#   coperc train --config configs/cvt-stage28.yaml --data data/v7 --seed 9 --out runs/cvt-s28-seed9   # and --seed 10
#   coperc average runs/cvt-s28-seed9/best.pt runs/cvt-s28-seed10/best.pt --out runs/cvt-s28/best.pt
#   coperc average coperc/weights/cvt.pt runs/cvt-s28/best.pt --out runs/cvt-s28soup/best.pt
#
# The next CVT stage ran it again from that cvt.pt on data/v8, the data of TVB's twenty-eighth
# stage; the mean of its two seeds averaged with its start is the shipped cvt.pt now
# (docs/model-card.md, "CVT on the rainy roundabout and merge too"):
#
#   coperc train --config configs/cvt-stage28.yaml --data data/v8 --seed 11 --out runs/cvt-s29-seed11   # and --seed 12
#   coperc average runs/cvt-s29-seed11/best.pt runs/cvt-s29-seed12/best.pt --out runs/cvt-s29/best.pt
#   coperc average coperc/weights/cvt.pt runs/cvt-s29/best.pt --out runs/cvt-s29soup/best.pt
kind: cvt
preset: cvt
model: {}
init_from: coperc/weights/cvt.pt
steps: 1000
batch_size: 8
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 9
threads: 1
vehicle_target: visible
