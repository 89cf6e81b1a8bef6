# Coefficients of a wavefront on a named modal basis.
std_msgs/Header header
uint64 frame_index                # frame the coefficients describe
string basis_id                   # control basis, e.g. "sample_b_pca"
string quantity                   # what the vector is, one of the constants below
string RECONSTRUCTED_RESIDUAL=reconstructed_residual   # RTC estimate from the WFS frame
string TRUE_RESIDUAL=true_residual                     # ground truth: residual OPD projected on the basis
string DISTURBANCE=disturbance                         # ground truth: telescope OPD projected on the basis
float64[] coefficients_m          # modal coefficients [m rms over the pupil]
