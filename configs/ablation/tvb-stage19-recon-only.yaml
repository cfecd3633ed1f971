# configs/ablation/tvb-stage19-freebits.yaml with the fused-map losses off: the loss is only the
# reconstruction through the posterior sample (and the KL, which free bits switch off below half a
# nat). With free bits alone the posterior left the latent unused. This asks whether the fused-map
# losses on the prior's candidates, which reward a head that ignores z, are what keeps it unused:
# if so, the KL should grow here. A diagnostic, not a recipe: BAF and the prior get no training.
# Result in docs/model-card.md ("Nineteenth stage and free bits").
#
#   coperc train --config configs/ablation/tvb-stage19-recon-only.yaml --data data/v3 --out runs/ro-seed31
#   coperc train --config configs/ablation/tvb-stage19-recon-only.yaml --data data/v3 --seed 32 --out runs/ro-seed32
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  free_nats: 0.5
  fused_weight: 0.0
  iou_weight: 0.0
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 31
threads: 1
vehicle_target: visible
