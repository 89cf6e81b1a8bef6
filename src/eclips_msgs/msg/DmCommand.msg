# A command from the RTC to the deformable mirror, and the loop's record of the frame it answers:
# the estimate it was computed from and the WFS frame's ground truth travel with it, so that one
# small message a frame is all the recorder needs at full rate.
std_msgs/Header header            # stamp: time the RTC issued the command (real time), or that of the frame answered (lockstep)
uint64 answers_frame_index        # WFS frame this command was computed from (first after the header: the recorder
                                  # counts frames missing from the record by its jumps)
uint64 frame_index                # command counter of the RTC
float64 exposure_end_s            # end of the exposure of that frame [s]; the DM applies the command a pure delay later
string basis_id                   # basis of modal values ("" for actuator space)
uint8 space                       # MODAL or ACTUATOR
uint8 MODAL=0
uint8 ACTUATOR=1
float64[] values_m                # modal coefficients [m rms] or actuator strokes [m]
bool safe_state                   # sent by the RTC in a safe state (loop open): answers no new frame, answers_frame_index repeats
float64[] estimate_m              # the RTC's estimate of the residual from that frame [m rms per mode]; empty in a safe state
float64[] true_residual_m         # ground truth of that frame (WfsFrame.true_residual_m), empty if the WFS had no basis
float64[] true_disturbance_m      # ground truth of that frame (WfsFrame.true_disturbance_m)
float64[] pseudo_open_loop_m      # the RTC's pseudo-open-loop telemetry of that frame: estimate_m + the DM state that exposure
                                  # saw, by the RTC's own commands and delay model [m rms per controlled mode]; empty when not closed
