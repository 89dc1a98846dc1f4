# quickstart (the small synthetic CPU run) with the label-space alignment of m3net-dl: the text
# classifier over every dataset's own classes (57, MiniLM text embeddings) and L_p2t. Points only.
description: "quickstart + label-space alignment (text classifier, L_p2t), SYNTHETIC benchmark, CPU-sized"
_base_: quickstart
experiment:
  name: quickstart-dl
model:
  head:
    type: text
    label_space: per_dataset
alignment:
  p2t: 1.0
