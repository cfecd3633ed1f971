# The previous shipped TVB's first stage (its second: tvb-unet-finetune.yaml): the paper's
# decoder, a U-Net over the prior net, trained from scratch. Its vehicle channel did not separate
# in 3000 steps (validation vehicle IoU 0.003); docs/model-card.md.
kind: tvb
preset: tvb
model:
  decoder_over_prior: true
  kl_warmup_steps: 300     # ramp the KL in: without it the posterior is ignored early on
steps: 3000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible    # a single car is trained on what its cameras can see
