# Ablation: the CVT baseline (configs/cvt.yaml) with TVB's BEV query (1/4 of the grid, 32x32)
# instead of CVT's 1/8. It tells apart the two things TVB and CVT differ in: if this model sees
# vehicles as configs/cvt.yaml does, TVB's finer query is not what blurs TVB's vehicles, and
# TVB's decoder (the U-Net over the prior net) is (docs/model-card.md).
kind: cvt
preset: cvt
model:
  query_stride: 4
  decoder_channels: [32, 16]
  context_dilations: []        # no decoder context blocks, as this ablation was trained
steps: 1500               # stopped after its step-1000 validation (docs/model-card.md)
batch_size: 8
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
