# configs/coop.yaml with channel augmentation: half the batches see every peer one stored frame
# late (200 ms in data written with --stride 2, placed with its pose then) and each peer is dropped
# with probability 0.2, so the fusion learns to live with late and missing messages.
#
#   coperc train --config configs/coop-augmented.yaml --fusion attfuse --data data/coop --out runs/coop-attfuse-aug-s0
kind: tvb
preset: tvb
model:                              # the shipped tvb.pt's latent, as in configs/coop.yaml
  spatial_latent: true
  latent_channels: [64]
  l2: 0.000001
  l3: 0.000001
init_from: coperc/weights/tvb.pt
freeze: [encoder, prior, posterior]
steps: 600
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 200
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
max_agents: 5
comm_range_m: 70.0
augment_delayed: 0.5
augment_delay: 2                    # simulated frames; data/v1 stores every second one
augment_loss: 0.2
