# The wavefront the DM adds: the full OPD map, published one applied command in record_decimation
# (for the recorder; the loop itself runs on DmState).
std_msgs/Header header            # stamp: time the command was applied
uint64 command_frame_index        # DmCommand.frame_index now applied
uint64 answers_frame_index        # WFS frame that command answered
float64 applied_time_s            # time the surface took this shape [s]
uint32 grid_size_px               # pixels across the pupil grid
float64 pixel_scale_m             # pupil-plane size of one pixel [m]
string pupil_id                   # pupil sampling of the map
uint32 clipped_actuators          # actuators held at a stroke limit by this command
float64[] opd_m                   # reflected OPD of the DM (2 x surface) [m], row-major
