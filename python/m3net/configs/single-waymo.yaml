# Standalone training on Waymo Open.
_base_: base
data:
  datasets: [waymo]
