# Standalone training on SemanticKITTI (the paper's single-dataset baseline).
_base_: base
description: "MinkUNet trained on SemanticKITTI alone (single-dataset baseline), GPU"
data:
  datasets: [semantickitti]
