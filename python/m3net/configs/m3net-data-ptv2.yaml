# M3Net data-space alignment (see m3net-data) with the PTv2+ backbone instead of MinkUNet.
_base_: m3net-data
description: "m3net-data with the PTv2+ backbone instead of MinkUNet, GPU"
model:
  backbone:
    name: ptv2
