# quickstart + the panoptic branch, sized for a (shared) 2-core CPU on the SYNTHETIC benchmark: the
# quickstart model and data (30 m scans, coarse voxels, narrow MinkUNet) with a narrow instance head
# (L1 offsets on thing points) and mean-shift clustering at evaluation; 3 x 30 iterations of batch 4.
# Reports mIoU and PQ / PQ† / RQ / SQ per dataset (synthetic data: says nothing about real scans).
# A short schedule: the scores are those of a briefly trained model (see benchmarks/RESULTS.md).
_base_: quickstart
description: "quickstart + panoptic on the SYNTHETIC benchmark, sized for a shared CPU (3 x 30 steps, ~14 min on 2 busy cores)"
experiment:
  name: quickstart-panoptic
panoptic:
  enabled: true
  loss_weight: 1.0
  head:
    conv_channels: [32, 16]   # the backbone's 32 output channels -> 32 -> 16 (release: 64 -> 64 -> 64 -> 32)
    hidden_channels: 16
train:
  epochs: 3
  iters_per_epoch: 30
