# A command from the RTC to the deformable mirror.
std_msgs/Header header            # stamp: time the RTC issued the command
uint64 frame_index                # command counter of the RTC
uint64 answers_frame_index        # WFS frame this command was computed from
float64 exposure_end_s            # end of the exposure of that frame [s]; the DM applies the command a pure delay later
string basis_id                   # basis of modal values ("" for actuator space)
uint8 space                       # MODAL or ACTUATOR
uint8 MODAL=0
uint8 ACTUATOR=1
float64[] values_m                # modal coefficients [m rms] or actuator strokes [m]
bool safe_state                   # sent by the RTC in a safe state (loop open): answers no new frame, answers_frame_index repeats
