# Standalone training on nuScenes with the PTv2+ backbone (the paper's single-dataset PTv2+ baseline).
_base_: single-nuscenes
description: "PTv2+ trained on nuScenes alone (single-dataset baseline), GPU"
model:
  backbone:
    name: ptv2
