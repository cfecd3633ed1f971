# The recipe of the shipped cvt.pt (its best.pt, step 15 500; docs/model-card.md, "A single run
# from scratch"), and the CVT baseline's half of the single-run recipe (configs/budget/tvb.yaml):
# preset cvt from fresh weights on the final data, 16 000 steps of batch 8 (175 min of training at
# the 1.5 to 1.9 steps/s of one thread: the TVB run's budget), lr 2e-3 as the chain's first CVT
# stage, cosine to a tenth. Resumable:
#
#   coperc train --config configs/budget/cvt.yaml --data data/v8 --out runs/budget-cvt            # then --resume
kind: cvt
preset: cvt
model: {}
steps: 16000
batch_size: 8
lr: 0.002
warmup_steps: 300
val_every: 500
val_limit: 0
val_samples: 4
seed: 13
threads: 1
vehicle_target: visible
