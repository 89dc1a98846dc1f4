# Zero-shot check of open-vocabulary prediction on the SYNTHETIC benchmark: quickstart-dl trained on
# two sensors only (SemanticKITTI- and nuScenes-like); the Waymo-like sensor's 22 classes are then
# predicted by name, never seen in training (benchmarks/bench_zero_shot.py, README "Open-vocabulary
# prediction").
description: "zero-shot check: quickstart-dl on two synthetic sensors; the third's classes are predicted by name"
_base_: quickstart-dl
experiment:
  name: zeroshot-dl
data:
  datasets: [semantickitti, nuscenes]
