# The full method (m3net) at quickstart size on the SYNTHETIC benchmark, CPU-sized: quickstart-df
# (cameras, stand-in image encoder -- NOT CLIP or SAM --, L_cma, L_v2p) plus the label-space
# alignment of quickstart-dl (text classifier over 57 classes, L_p2t) and L_v2t / L_i2p.
description: "the full method at quickstart size (stand-in image encoder, NOT CLIP/SAM), SYNTHETIC benchmark, CPU-sized"
_base_: quickstart-df
experiment:
  name: quickstart-m3net
model:
  head:
    type: text
    label_space: per_dataset
alignment:
  p2t: 1.0
  v2t: 1.0
  i2p: 1.0
