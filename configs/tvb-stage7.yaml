# Seventh stage of TVB (shipped until the eighth, seed 5): context blocks in the decoder. TVB
# lost drivable area and lanes to CVT; its query is 4x finer than CVT's, so its one 3x3 block
# after the cross-view layer sees 10 m around a cell where CVT's sees 20 m. Three dilated
# context blocks (dilations 1, 2, 4; the preset's `context_dilations`) on the decoder's input
# widen that by 7 query cells (14 m) each way (decoder.py, ContextBlock). They start as the
# identity, so step 0 is the sixth-stage TVB. The encoder stays frozen: the BEV features
# vehicles send do not change.
# Its control is configs/ablation/tvb-stage7-control.yaml, the same run without the blocks.
# Result, two seeds (docs/model-card.md, "Seventh stage"): paired frame by frame, ahead of the
# control and of the sixth stage on every class of the intersection and in rain, in both seeds.
#
#   coperc train --config configs/tvb-stage7.yaml --data data/v3 --out runs/tvb-s7-context
kind: tvb
preset: tvb
model:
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
seed: 5
threads: 1
vehicle_target: visible
