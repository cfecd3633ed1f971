# The CVT baseline with TVB's decoder context blocks (three dilated residual bottlenecks,
# dilations 1, 2 and 4, that start as the identity; the preset `cvt` builds them), trained 6000
# steps more than the fourth stage. Up to the fourth stage the two had the same recipes; TVB then
# had three stages of 2000 steps more (the fifth and sixth trained the whole model, the seventh
# its decoder with the encoder frozen). This gives CVT the same decoder and as many steps, so
# that "TVB ahead of CVT" is judged against a baseline trained as long (docs/model-card.md,
# "CVT trained as long as TVB").
#
# It ran from the fourth-stage cvt.pt; the cvt.pt shipped since 2026-12-24 is its result trained further
# on data/v6 (configs/cvt-stage27.yaml).
#
#   coperc train --config configs/cvt-context.yaml --data data/v3 --out runs/cvt-context
kind: cvt
preset: cvt
model: {}
init_from: coperc/weights/cvt.pt
steps: 6000
batch_size: 8
lr: 0.0005
warmup_steps: 50
val_every: 750
val_limit: 0
val_samples: 4
seed: 5
threads: 1
vehicle_target: visible
