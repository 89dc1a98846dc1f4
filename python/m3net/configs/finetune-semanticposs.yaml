# Transfer fine-tuning to SemanticPOSS (40-beam Pandora, 13 classes; val = sequence 02), the paper's
# knowledge-transfer experiment (Table 3): initialise from a trained m3net run, add this dataset's
# classes and its own decoupled-BN domain, fine-tune on a label budget:
#   m3net-train --config finetune-semanticposs model.init=runs/m3net-data-... data.label_budget=10%
# Without model.init the same preset trains from scratch (the comparison). The model.backbone
# settings must be those of the checkpoint (a mismatch is an error naming the tensor).
# data.roots.semanticposs=null uses the SYNTHETIC semanticposs sensor (m3net-synth; not real data).
_base_: m3net-data
experiment:
  name: finetune-semanticposs
data:
  datasets: [semanticposs]
