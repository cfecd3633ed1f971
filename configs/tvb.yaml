# The shipped TVB (coperc/weights/tvb.pt) at the CPU default size (4 cameras 96x128, BEV 128x128
# at 0.5 m), preset "tvb": the geometric prior (one projected cross-view layer over the merged
# stride-4 features) and CVT's decoder from x (decoder_over_prior false: with the paper's U-Net
# over the prior net the vehicle channel did not learn, configs/ablation/tvb-unet*.yaml).
# The encoder starts from the trained CVT baseline's (configs/cvt.yaml, coperc/weights/cvt.pt),
# as the paper builds TVB on a CVT backbone: its BEV query is resampled from CVT's 1/8 grid to
# TVB's 1/4; the CFLOW parts, decoder, head and BAF are trained from scratch on top.
# Every ModelConfig field can be overridden under `model:`. Data and commands: docs/model-card.md.
kind: tvb
preset: tvb
model:
  context_dilations: []        # no decoder context blocks, as this stage was trained
  latent_stride: 1            # the paper's per-cell head and per-candidate BAF, as this stage was trained
  baf_per_candidate: true
  kl_warmup_steps: 300
encoder_from: coperc/weights/cvt.pt
steps: 2000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
