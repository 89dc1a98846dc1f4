# Standalone training on nuScenes.
_base_: base
description: "MinkUNet trained on nuScenes alone (single-dataset baseline), GPU"
data:
  datasets: [nuscenes]
