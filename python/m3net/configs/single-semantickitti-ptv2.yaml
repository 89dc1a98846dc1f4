# Standalone training on SemanticKITTI with the PTv2+ backbone (the paper's single-dataset PTv2+ baseline).
_base_: single-semantickitti
description: "PTv2+ trained on SemanticKITTI alone (single-dataset baseline), GPU"
model:
  backbone:
    name: ptv2
