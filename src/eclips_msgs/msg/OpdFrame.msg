# One optical path difference map of the telescope pupil (or of a DM, see DmSurface).
# The map is row-major, grid_size_px x grid_size_px, zero outside the pupil.
std_msgs/Header header            # stamp: end of the exposure window (simulated or wall clock)
uint64 frame_index                # loop frame counter, starts at 0, strictly increasing
uint32 grid_size_px               # pixels across the square grid
float64 pixel_scale_m             # pupil-plane size of one pixel [m]
string pupil_id                   # identifies the pupil sampling, e.g. "luvoir_a_128px"
string basis_id                   # control basis the series belongs to ("" if none)
float64 exposure_start_s          # start of the window this OPD represents [s]
float64 exposure_s                # length of that window [s]; 0 = instantaneous sample
float64[] opd_m                   # OPD [m], length grid_size_px^2
float64[] basis_coefficients_m    # opd_m projected on basis_id's modes [m rms], static part kept (what
                                  # PcaBasis.project(opd_m, remove_mean=False) gives), when the source
                                  # knows it from its modal form; empty otherwise
