# A second stage tried on top of configs/tvb.yaml (init_from runs/tvb/best.pt) with vehicles
# weighted 4x more (pos_weight 16). It helped the first shipped TVB; on the current one it made
# every class worse (validate, accumulated mean IoU 0.183 at its best against 0.257), so the
# shipped tvb.pt is configs/tvb.yaml alone: docs/model-card.md.
kind: tvb
preset: tvb
model:
  pos_weight: [16.0, 1.0, 4.0]
init_from: runs/tvb/best.pt
steps: 900
batch_size: 4
lr: 0.001
warmup_steps: 50
val_every: 300
val_limit: 120
val_samples: 4
seed: 1
threads: 1
vehicle_target: visible
