# Third stage of the shipped TVB (coperc/weights/tvb.pt): the second stage (configs/tvb-finetune.yaml)
# was still improving at its last step, and the roundabout stayed the weakest scenario. This one
# continues from the second stage's weights on data/v3: data/v2 plus 48 short roundabout episodes and
# 32 short intersection episodes, half of them rainy (docs/model-card.md, "Data"). Same model and
# loss; a lower peak learning rate than the second stage's, since it starts from trained weights.
#
#   coperc train --config configs/tvb-stage3.yaml --data data/v3 --out runs/tvb-s3
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  latent_stride: 1            # the paper's per-cell head and per-candidate BAF, as this stage was trained
  baf_per_candidate: true
  kl_warmup_steps: 0
init_from: coperc/weights/tvb.pt
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
