# Ablation: does TVB lose drivable area and lanes to CVT for want of BEV context? TVB's query
# is 4x finer than CVT's, so its one 3x3 block after the cross-view layer sees 10 m around a
# cell where CVT's sees 20 m. Three dilated context blocks (dilations 1, 2, 4) on the decoder's
# input widen that by 7 query cells (14 m) each way, to about 38 m (decoder.py, ContextBlock).
# They start as the identity, so step 0 is the sixth-stage TVB. The encoder stays frozen: the BEV
# features vehicles send do not change. Its control is configs/ablation/tvb-stage7-control.yaml,
# the same run without the blocks.
#
#   coperc train --config configs/ablation/tvb-stage7-context.yaml --data data/v3 --out runs/tvb-s7-context
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  context_dilations: [1, 2, 4]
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
