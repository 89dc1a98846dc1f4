# The full M3Net: data-, feature- and label-space alignment (paper sec. 3.2-3.4). m3net-df (cameras,
# frozen image encoder E_img, L_cma, domain-aware module + L_v2p) plus the label-space alignment of
# m3net-dl: the text classifier over every dataset's own classes (57, frozen MiniLM text embeddings
# of the paper's prompts), L_p2t, and on the point-pixel pairs L_v2t (pixel-text InfoNCE through a
# trainable pixel projection) and L_i2p (point logits follow the paired image logits). All loss
# weights 1.0, as in the paper. The image encoder is the offline stand-in unless
# model.image_encoder.name=clip|sam with a local checkpoint (see README "Image and text encoders").
description: "the full M3Net: data + feature + label-space alignment (L_cma, L_v2p, L_p2t, L_v2t, L_i2p), GPU"
_base_: m3net-df
model:
  head:
    type: text
    label_space: per_dataset
alignment:
  p2t: 1.0
  v2t: 1.0
  i2p: 1.0
