# Parameters of the whole loop, one section per node (ROS 2 parameter-file form).
# Defaults follow the paper's Table 1 where the node models it.
telescope:
  ros__parameters:
    rate_hz: 100.0
    timing: realtime
    source: placeholder
    grid_size_px: 32
    max_frames: 0
wfs:
  ros__parameters:
    rate_hz: 100.0
    grid_size_px: 32
    magnitude_v: 5.0
    seed: 1
rtc:
  ros__parameters:
    rate_hz: 100.0
    grid_size_px: 32
    magnitude_v: 5.0
    gain: 0.5
    basis_id: placeholder_tip_tilt_focus
dm:
  ros__parameters:
    grid_size_px: 32
    basis_id: placeholder_tip_tilt_focus
