# The shape the deformable mirror took, published each time a command is applied: what the WFS
# needs to form its exposures. The OPD follows from the DM model (eclips_dm.driver.DmDriver):
# the fitted modes' OPD for modal_m, or the influence functions for actuators_m when clipped.
# The full OPD map goes to the recorder on its own decimated topic (DmSurface).
std_msgs/Header header            # stamp: time the command was applied
uint64 state_index                # counter of the states this DM published, consecutive: a jump is a state that never arrived
uint64 command_frame_index        # DmCommand.frame_index now applied
uint64 answers_frame_index        # WFS frame that command answered
float64 applied_time_s            # time the mirror took this shape [s]
string basis_id                   # basis of modal_m
uint32 clipped_actuators          # actuators held at a stroke limit by this command
float64[] modal_m                 # modal command applied [m rms of OPD per mode]
float64[] actuators_m             # surface strokes after clipping [m]: only when clipped_actuators > 0, else empty
