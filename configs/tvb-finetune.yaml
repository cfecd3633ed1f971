# Second stage of the shipped TVB (coperc/weights/tvb.pt): continue from configs/tvb.yaml's
# weights at step 1500 (`cp runs/tvb-long/best.pt runs/tvb-long-step1500.pt` while that was its
# best) with vehicles weighted 4x more (pos_weight 16), because the vehicle channel had not yet
# separated from its spatial prior. Its best.pt (step 300) is the shipped file: docs/model-card.md.
kind: tvb
preset: tvb
model:
  pos_weight: [16.0, 1.0, 4.0]
init_from: runs/tvb-long-step1500.pt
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
