# Coefficients of a wavefront on a named modal basis.
std_msgs/Header header
uint64 frame_index                # frame the coefficients describe
string basis_id                   # control basis, e.g. "sample_b_pca"
string quantity                   # what the vector is, one of the constants below
# Values of quantity. RECONSTRUCTED_RESIDUAL: estimate of the RTC from the WFS frame.
# TRUE_RESIDUAL: ground truth, the residual OPD projected on the basis.
# DISTURBANCE: ground truth, the telescope OPD projected on the basis.
# COMMAND: the command of the RTC to the DM, in the same basis.
# PSEUDO_OPEN_LOOP: the RTC's estimate plus the DM state the exposure saw (what a flat DM would have measured).
# (String constants take no trailing comment.)
string RECONSTRUCTED_RESIDUAL=reconstructed_residual
string TRUE_RESIDUAL=ground_truth_residual
string DISTURBANCE=ground_truth_disturbance
string COMMAND=command
string PSEUDO_OPEN_LOOP=pseudo_open_loop
float64[] coefficients_m          # modal coefficients [m rms over the pupil]
