# Something the loop did that its data must be read with: frames missing from the
# record, a node that fell silent, stopped, died or came back, a node state such as
# an RTC that skips every frame, a bag that could not be written. Published on
# /eclips/events by the recorder, the supervisor (NODE_DIED), every loop node (NODE_STATE) and the RTC
# (CONTROLLER_UPDATE);
# the recorder writes them all into its bag.
std_msgs/Header header            # stamp: time the event was detected (wall clock)
uint8 kind                        # one of the constants below
uint8 FRAME_GAP=0
uint8 NODE_SILENT=1
uint8 NODE_BACK=2
uint8 NODE_STOPPED=3
uint8 WRITE_FAILED=4
uint8 NODE_DIED=5                 # its process exited during the run (seen by the supervisor; message: exit status)
uint8 NODE_STATE=6                # the node entered or left a state its data must be read with (message: which, why)
uint8 CONTROLLER_UPDATE=7         # the RTC swapped in a controller learned from telemetry, or refused one (message: which, why)
string reporter                   # node that detected the event
string node_name                  # NODE_SILENT, NODE_BACK, NODE_STOPPED, NODE_DIED, NODE_STATE: the node concerned, else empty
string topic                      # FRAME_GAP: the topic with missing frames, else empty
uint64 first_missing_frame        # FRAME_GAP: first frame index that never arrived
uint64 last_missing_frame         # FRAME_GAP: last frame index that never arrived
uint64 span_start_ns              # start of the span without data [ns since epoch]: receive time of the last message or status before it
uint64 span_end_ns                # end of the span [ns since epoch]: receive time of the first message or status after it; 0 while it lasts
string message                    # what happened, in words
