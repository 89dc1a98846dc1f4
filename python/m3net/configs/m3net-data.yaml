# M3Net data-space alignment (paper Sec. 3.2): dataset-specific voxel sizes, ground-plane offset
# sigma from each sensor's mounting height, decoupled (per-dataset) BatchNorm; batches may mix datasets.
_base_: base
description: "M3Net data-space alignment (per-dataset voxels, ground offsets, decoupled BN), paper sizes, GPU"
data:
  datasets: [semantickitti, nuscenes, waymo]
  shared_voxel_size: null
  ground_alignment:
    mode: sensor_height
model:
  norm:
    type: decoupled
