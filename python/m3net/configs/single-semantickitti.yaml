# Standalone training on SemanticKITTI (the paper's single-dataset baseline).
_base_: base
data:
  datasets: [semantickitti]
