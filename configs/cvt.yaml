# The deterministic CVT baseline, same data, geometric prior and recipe as tvb.yaml; its BEV
# query is CVT's 1/8 of the grid (TVB's is 1/4). Batch 8: a step costs about half of TVB's.
# coperc/weights/cvt.pt; TVB is compared with it.
kind: cvt
preset: cvt
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
steps: 3000
batch_size: 8
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible    # a single car is trained on what its cameras can see
