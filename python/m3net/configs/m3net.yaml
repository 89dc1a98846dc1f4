# The full M3Net: data-, feature- and label-space alignment (paper sec. 3.2-3.4). m3net-dl plus the
# cameras (point-pixel pairs through the frozen image encoder, model.image_encoder) for L_v2t
# (pixel-text InfoNCE through a trainable pixel projection) and L_i2p (point logits follow the
# paired image logits), all weights 1.0 as in the paper.
_base_: m3net-dl
cameras:
  enabled: true
alignment:
  v2t: 1.0
  i2p: 1.0
