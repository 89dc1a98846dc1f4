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
