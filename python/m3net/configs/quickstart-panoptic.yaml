# quickstart + the panoptic branch, sized for a 2-core CPU on the SYNTHETIC benchmark: the
# quickstart model and data (30 m scans, coarse voxels, narrow MinkUNet) with the instance head
# (L1 offsets on thing points) and mean-shift clustering at evaluation; 8 x 60 iterations.
# Reports mIoU and PQ / PQ† / RQ / SQ per dataset (synthetic data: says nothing about real scans).
_base_: quickstart
experiment:
  name: quickstart-panoptic
panoptic:
  enabled: true
  loss_weight: 1.0
train:
  epochs: 8
