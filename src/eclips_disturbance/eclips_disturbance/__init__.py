"""Telescope disturbance: LUVOIR-A pupil, synthetic OPD series, PCA, rosbag2 bags and the telescope node."""
