# quickstart + feature-space alignment on the SYNTHETIC three-sensor benchmark, CPU-sized: the
# quickstart's data, model and schedule, with the cameras in the data path, the offline stand-in
# image encoder (fixed per-patch colour / gradient statistics, 16 channels -- NOT CLIP or SAM, so
# scores with it say nothing about CLIP/SAM features), L_cma and the domain-aware module's L_v2p.
# Images are resized to 112x208 (7x13 stand-in cells) to keep the CPU budget.
# Measured wall time and mIoU: benchmarks/RESULTS.md ("Feature-space alignment").
description: "quickstart + feature-space alignment with the offline stand-in image encoder (NOT CLIP/SAM), SYNTHETIC benchmark, CPU-sized"
_base_: quickstart
experiment:
  name: quickstart-df
cameras:
  enabled: true
feature_alignment:
  enabled: true
  weights: {cma: 1.0, v2p: 1.0}
model:
  image_encoder:
    input_hw: [112, 208]
