# M3Net data + feature-space alignment (paper Sec. 3.2): everything of m3net-data, plus the cameras
# in the training data path, a frozen image encoder E_img (model.image_encoder: the offline stand-in
# by default -- fixed per-patch colour / gradient statistics, NOT CLIP or SAM; point
# model.image_encoder.name=clip|sam and .checkpoint at a local checkpoint for the real thing), the
# projection head (L_cma, eq. cos-loss1) and the domain-aware module (L_v2p, eq. cos-loss2).
# Training samples carry their camera images (decoded once, resized to the encoder's input) or,
# with model.image_encoder.feature_cache, the cached features of m3net-cache-features.
description: "M3Net data + feature-space alignment (cameras, frozen image encoder, L_cma, domain-aware L_v2p), paper sizes, GPU"
_base_: m3net-data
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
