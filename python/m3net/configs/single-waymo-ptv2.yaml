# Standalone training on Waymo Open with the PTv2+ backbone (the paper's single-dataset PTv2+ baseline).
_base_: single-waymo
description: "PTv2+ trained on Waymo Open alone (single-dataset baseline), GPU"
model:
  backbone:
    name: ptv2
