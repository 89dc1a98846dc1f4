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
  domain_aware:
    # Departs from the paper's eq. fea-forward2 (F_vf = MLP(...), `output: mlp`): F_vf = the camera's
    # own features F_v + MLP(...), the MLP's last layer zero-initialised, because the literal module
    # starts nearly constant and L_v2p then pulls F_vf and F^_p onto one direction. On the SYNTHETIC
    # oracle diagnostic (benchmarks/RESULTS.md, "L_v2p collapse: residual output and stop-gradient")
    # residual leaves F^_p closer to the image features (cosine at the pairs after 60 steps without
    # L_cma 0.27 vs -0.11) but does not stop F_vf and F^_p drifting onto one direction; L_cma (on
    # here) is what anchors F^_p.
    # output: mlp restores the paper's module.
    output: residual
model:
  image_encoder:
    input_hw: [112, 208]
