# CPU sensor-gap check: naive joint vs D at the quickstart voxel ratio vs D with nuScenes at the 64-beam voxel.
- {name: naive, preset: naive-joint, overrides: ["data.shared_voxel_size={shared_voxel}"]}
- {name: D, preset: m3net-data}
- {name: D-nus0.3, preset: m3net-data, overrides: ["data.voxel_size.nuscenes=0.3"]}
