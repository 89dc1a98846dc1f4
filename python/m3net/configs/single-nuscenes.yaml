# Standalone training on nuScenes.
_base_: base
data:
  datasets: [nuscenes]
