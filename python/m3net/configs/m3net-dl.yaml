# M3Net data- + label-space alignment (paper sec. 3.2 + 3.3), points only: m3net-data with the
# text-embedding classifier (logits <f, t_q> / tau against frozen class text embeddings of the
# paper's prompts, here all-MiniLM-L6-v2) over every dataset's own classes (57), trained with
# cross-entropy + Lovasz + L_p2t (weights 1.0, as in the paper). L_v2t / L_i2p need cameras: m3net.
# The text embeddings are computed once and cached (model.text_encoder.cache_dir); on a machine
# without the MiniLM package, copy that cache there (m3net-cache-features text --config m3net-dl).
description: "M3Net data + label-space alignment (text-embedding classifier over 57 own classes, L_p2t), points only, GPU"
_base_: m3net-data
model:
  head:
    type: text
    label_space: per_dataset
alignment:
  p2t: 1.0
