# Second stage of the previous shipped TVB: continue from tvb-unet.yaml's weights at its last
# step (runs/tvb/last.pt) with vehicles weighted 4x more (pos_weight 16), because after the first
# stage the vehicle channel had not separated from its prior (test vehicle IoU 0.105 after it).
kind: tvb
preset: tvb
model:
  decoder_over_prior: true
  pos_weight: [16.0, 1.0, 4.0]
init_from: runs/tvb/last.pt
steps: 1000
batch_size: 4
lr: 0.001
warmup_steps: 50
val_every: 250
val_limit: 240
val_samples: 4
seed: 1
threads: 2
vehicle_target: visible
