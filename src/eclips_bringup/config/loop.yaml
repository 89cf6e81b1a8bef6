# Parameters of the whole loop in ROS 2 parameter-file form. `/**` holds what every
# node must agree on; each node's own section follows. Defaults follow the paper's
# Table 1 and section 4 (1.5 frames of pure delay, 1 e- read noise, 64 px WFS,
# 1.06 lambda/D Zernike dot, 64x64 DM).
#
# `eclips_loop --sample B --magnitude-v 0 --rate-hz 1000 ...` writes a run folder
# with a copy of this file completed with the run's choices and generated inputs
# (bag, basis, calibration, optimised controllers); pass --params-file to run a
# file of your own instead.
# How the loop's nodes share processes (eclips_bringup.nodes): composed (telescope, WFS,
# RTC and DM in one process, direct calls between them; the recorder apart), processes (one
# each), or groups: e.g. groups: ["telescope,wfs,dm", "rtc"]. Where they run
# (eclips_bringup.hosts, docs/distributed.md): host_backend local (this machine) or netns
# (a network namespace per host, root only), with hosts: ["bench=telescope,dm", "camera=wfs"].
# dds_transport: shm (shared memory between processes, UDP on 127.0.0.1 besides) or udp
# (UDP on 127.0.0.1 only). Use udp for a run whose nodes you will kill: over shared memory
# a node killed by a signal can leave its peers' frames reaching no reader for the rest of
# the run (docs/faults.md); what udp costs the loop has not been measured.
eclips_loop:
  ros__parameters:
    deployment: composed
    host_backend: local
    dds_transport: shm
/**:
  ros__parameters:
    rate_hz: 1000.0            # loop frame rate [Hz]; the WFS exposes for the whole frame
    timing: lockstep           # lockstep (simulated time) or realtime (wall clock)
    delay_frames: 1.5          # pure delay, exposure end -> DM applied [frames]
    grid_size_px: 128          # pupil grid of the OPD frames and DM surfaces
    pixels_across: 64          # WFS detector pixels across the pupil
    num_modes: 10              # controlled modes (first PCA modes of the series)
    basis_file: ""             # control basis (PcaBasis npz stored with the bag)
    num_actuators_across: 64   # DM actuators across the pupil (the DM and the WFS's model of it)
    read_noise_e: 1.0          # WFS detector read noise [e- rms]: the WFS draws it, the RTC expects it
    # Full frames (OPD, WFS image, DM surface) published on the /record topics, one in N
    # (0 = none); `recorded` makes every node wait for the recorder before frame 0.
    record_decimation: 10
    recorded: false
    # SCHED_FIFO priority of each node's threads, 0 = the normal scheduler. Needs
    # CAP_SYS_NICE or an rtprio limit. `eclips_loop --realtime-priority N` sets
    # telescope N+4, dm N+3, rtc N+2, wfs N+1, recorder N (eclips_common.realtime).
    realtime_priority: 0
telescope:
  ros__parameters:
    # synthetic (generated at start-up) or bag (bag_path); the run folders of eclips_loop
    # set bag (the sample's, written by eclips_bringup.prepare, or RunSpec.bag_path).
    source: synthetic
    bag_path: ""
    replay_mode: loop
    exposure_average: true     # publish the OPD averaged over each exposure (H_WFS)
    # float32: half the bytes read a frame; each pixel within 2.5e-6 of the sum of its terms'
    # magnitudes (on sample B 1.85e-17 m at most, benchmarks/bench_synthesis_precision.py).
    # float64: exact to float64 rounding.
    synthesis_dtype: float32
    # Modal frames synthesised together in one matrix-matrix product: the synthesis matrix
    # is read once per block, not once a frame; 1 = each frame on its own.
    synthesis_block_frames: 16
    max_frames: 0              # 0: run until stopped
wfs:
  ros__parameters:
    magnitude_v: 0.0
    dot_diameter_lod: 1.06
    seed: 1
rtc:
  ros__parameters:
    calibration_file: ""       # from eclips_calibrate
    controller_file: ""        # from the analytic optimiser; '' = integrator_gain on every mode
    integrator_gain: 0.3
    # Faults (docs/faults.md). realtime only: no WFS frame for this many frame
    # periods puts the DM in its safe state (detected within one more period).
    wfs_timeout_frames: 3
    # realtime only: a WFS frame reaching the RTC more than this many frames after its
    # exposure ended is skipped (the DM holds) instead of answered late; 0 = never.
    # Too low, and the machine's own stalls (30-80 ms seen here) lose frames even at
    # 100 Hz; too high, and the queue after a stall delays the loop enough to diverge.
    # A frame older than the delay past which the controllers' loop is unstable is
    # skipped too, when that is less (ArmaBank.stable_delay_frames; the RTC logs it).
    max_frame_age_frames: 10.0
    safe_state: hold           # hold: repeat the last command; bleed: scale it by bleed_factor_per_frame each frame
    bleed_factor_per_frame: 0.99
    # Opens the loop when the rms of the reconstructed residual of the controlled
    # modes, over 10 frames, passes this [m] and divergence_noise_factor times the
    # rms the WFS noise alone gives it (photon and read noise of the image's flux
    # through the reconstructor, echoed by each mode's closed loop): the noise, ~1.2
    # nm a frame on 10 modes at M_V = 10 and 1 kHz, does not open the loop.
    divergence_threshold_m: 1.0e-9
    divergence_noise_factor: 3.0
    # Frames after the loop closes (start, resume after an outage) that the divergence
    # detector does not judge: the start-up transient, and late first commands.
    divergence_grace_frames: 100
    # fixed: controller_file, or integrator_gain on every mode. learned_predictor (POL
    # predictor by ridge least squares), lqg (oscillators + continuum identified from
    # POL, Kalman filter and LQ regulator), adaptive_integrator (gains re-optimised on
    # the PSDs of POL): start as fixed, learn from the pseudo-open-loop telemetry and
    # swap the learned controller in between frames once it passes the pole check
    # (docs/controllers.md).
    controller: fixed
    learning_update_period_s: 2.0   # between two fits (simulated time in lockstep)
    learning_window_s: 10.0         # telemetry a fit uses, the most recent
    learning_min_window_s: 2.0      # telemetry before the first fit
    learning_max_fits: 0            # then the controller in use stays (frozen); 0 = no limit
    # A fit must keep the loop stable with the delay off by this many frames; 0 = nominal
    # only. Learned controllers are tuned to the delay (docs/closed_loop.md): in real time
    # on a loaded machine, late commands can make them diverge (the RTC then opens the loop).
    learning_delay_margin_frames: 0.0
    predictor_order: 10
    predictor_regularisation: -1.0  # ridge weight; -1 = chosen by cross-validation on the window
    lqg_max_lines: 2
dm:
  ros__parameters:
    stroke_m: 1.0e-6           # surface stroke of each actuator [m]
    # realtime only: no command (the RTC sends one every frame, safe-state ones included)
    # for this many frame periods puts the DM in its safe state: it holds its shape and
    # says so (status, NODE_STATE event); the next command puts it back. 0 = never.
    command_timeout_frames: 5
recorder:
  ros__parameters:
    output_dir: runs
