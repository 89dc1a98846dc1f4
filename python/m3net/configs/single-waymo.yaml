# Standalone training on Waymo Open.
_base_: base
description: "MinkUNet trained on Waymo Open alone (single-dataset baseline), GPU"
data:
  datasets: [waymo]
