# A global layer on soup29 (coperc/weights/tvb.pt): after the geometric cross-view layer, a dense CVT
# layer over every camera's stride-16 backbone map (6 x 8 tokens a camera with the default rig), so
# each 2 m query cell also sees the whole scene, not only its pillar's projections. TVB trails the
# CVT on drivable area and lanes at night and in rain, where a cell's own pixels are dark. The layer
# starts as the identity, so step 0 is soup29. Otherwise configs/tvb-stage21.yaml's recipe, whose
# seeds 51 and 52 from the same tvb.pt are its control (runs/tvb-next-seed51, -seed52: soup30).
#
#   coperc train --config configs/tvb-global.yaml --data data/v8 --seed 51 --out runs/global-seed51   # and --seed 52
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
  global_strides: [16]
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 51
threads: 1
vehicle_target: visible
