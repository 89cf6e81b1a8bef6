# Telemetry of one loop node, published at a low rate.
std_msgs/Header header
string node_name
string state                      # e.g. "running", "skipping", "open_loop", "safe_hold", "stopped"
uint64 frames_processed
uint64 frames_rejected            # NaN/inf, wrong size, wrong basis, out of order, duplicates
uint64 frames_late                # frames that missed their deadline
uint64 frames_lost                # frame indices never received
uint64 frames_skipped             # frames received and deliberately left unanswered (the RTC: too old at arrival)
uint64 frames_before_start        # frames received before the node's outputs were matched (dropped: the loop was not closed yet)
uint64 last_frame_index
float64 processing_time_mean_s    # time spent in the callback of the node
float64 processing_time_max_s
float64 latency_last_s            # receive time minus the source frame stamp
string message                    # last warning or error, "" if none
string[] input_topics             # the loop topics this node takes data from
uint64[] inputs_lost              # per input topic: messages whose counter was skipped (they never arrived)
uint64 warnings_repeated          # warnings counted but not logged (one log line per kind and second)
