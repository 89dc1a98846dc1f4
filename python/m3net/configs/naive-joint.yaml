# Naive joint training (paper Table 1, first row): the three datasets merged with no alignment --
# one voxel size for all, sensor-frame coordinates, one shared BatchNorm.
_base_: base
description: "naive joint training: datasets merged without alignment (paper Table 1 baseline), GPU"
data:
  datasets: [semantickitti, nuscenes, waymo]
  shared_voxel_size: 0.05
  ground_alignment:
    mode: none
model:
  norm:
    type: batchnorm
