# Eighth stage of TVB (seed 8, shipped until the tenth): the seventh stage's model, 2000 more
# steps of the sixth stage's recipe (the whole model trained, encoder included). The CVT
# baseline trained 6000 steps past its fourth stage (configs/cvt-context.yaml) gained on every
# class of every split; TVB, whose batch is half CVT's, had then seen half CVT's samples since
# the fourth stage. This asks whether TVB too was short of training. It changes the encoder, so
# the cooperative TVBs were retrained over it (docs/model-card.md, "Cooperative TVBs").
# Result, two seeds (docs/model-card.md, "Eighth stage"): paired frame by frame, ahead of the
# seventh stage on every class of the intersection and the rain in both; seed 8 had the better
# validation and shipped.
#
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --out runs/tvb-s8              # --seed 8, the config's
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 7 --out runs/tvb-s8-seed7
# The ninth and tenth stages are this recipe twice more, each from the stage before (the ninth
# from the shipped eighth, `coperc/weights/tvb.pt` at the time; docs/model-card.md, "Ninth and
# tenth stages"):
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 10 --out runs/tvb-s9-seed10
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/tvb-s9-seed10/best.pt \
#       --seed 12 --out runs/tvb-s10-seed12
# The eleventh, from the shipped tenth, and the twelfth (shipped), from the eleventh:
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 13 --out runs/tvb-s11-seed13
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/tvb-s11-seed13/best.pt \
#       --seed 15 --out runs/tvb-s12-seed15
# The thirteenth, from the shipped twelfth, the fourteenth from it, and the fifteenth (shipped until the
# eighteenth) from that:
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 19 --out runs/tvb-s13-seed19
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/tvb-s13-seed19/best.pt \
#       --seed 21 --out runs/tvb-s14-seed21
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/tvb-s14-seed21/best.pt \
#       --seed 24 --out runs/tvb-s15-seed24
# The sixteenth, from the shipped fifteenth, the seventeenth from it in two seeds, and the mean of
# those three (`coperc average`, docs/model-card.md, "Weight averaging"):
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 25 --out runs/tvb-s16-seed25
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/tvb-s16-seed25/best.pt \
#       --seed 27 --out runs/tvb-s17-seed27                                            # and --seed 28
#   coperc average runs/tvb-s16-seed25/best.pt runs/tvb-s17-seed27/best.pt runs/tvb-s17-seed28/best.pt \
#       --out runs/soup17/best.pt
# The eighteenth (shipped) from that mean, in two seeds, and their mean:
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --init-from runs/soup17/best.pt \
#       --seed 29 --out runs/tvb-s18-seed29                                            # and --seed 30
#   coperc average runs/tvb-s18-seed29/best.pt runs/tvb-s18-seed30/best.pt --out runs/soup18/best.pt
# The nineteenth (not shipped) from the shipped eighteenth, in two seeds,
# and their mean:
#   coperc train --config configs/tvb-stage8.yaml --data data/v3 --seed 31 --out runs/ctl-seed31   # and --seed 32
#   coperc average runs/ctl-seed31/best.pt runs/ctl-seed32/best.pt --out runs/soup19-ctl/best.pt
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 8
threads: 1
vehicle_target: visible
