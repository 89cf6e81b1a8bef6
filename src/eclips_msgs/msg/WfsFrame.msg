# One detector image of the Zernike wavefront sensor, with the ground truth of its exposure.
std_msgs/Header header            # stamp: end of the exposure
uint64 frame_index                # index of the telescope frame this exposure ends with
float64 exposure_start_s          # start of the exposure [s]
float64 exposure_s                # exposure time [s]
uint32 grid_size_px               # detector pixels across the pupil image (8..128)
float64 pixel_scale_m             # pupil-plane size of one detector pixel [m]
string pupil_id                   # pupil sampling of the image
float64 star_magnitude_v          # V magnitude of the guide star used for photon noise
float64[] image_e                 # photo-electrons per pixel, row-major, grid_size_px^2
string basis_id                   # basis of the ground truth ("" and empty vectors without one)
float64[] true_residual_m         # the exposure's residual OPD (telescope minus DM) projected on the basis [m rms]
float64[] true_disturbance_m      # the exposure's telescope OPD projected on the basis [m rms]
