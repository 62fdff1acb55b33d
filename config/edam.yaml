# edam node parameters, in the ROS 2 params format. Every key below is also a ROS parameter
# of its node (`ros2 param list /edam/tracker`); nested keys become dotted names
# (`tsdf.voxel_size_m`). Parameters are read at start: change them here and restart the node.
# Missing keys take the documented defaults (`edam node NODE --print-params` shows them all).

/**:
  ros__parameters:
    use_sim_time: false

depth:
  ros__parameters:
    # network: the ONNX depth network (monocular scope); topic: pair each image with
    # /endoscope/depth (32FC1 metres) of the same stamp (a stereo scope's depth, or ground
    # truth); stereo: pair it with /endoscope/right/image_raw of the same stamp and match the
    # rectified pair here (baseline from /endoscope/right/camera_info P[3] = -fx * baseline).
    source: network
    # raw: sensor_msgs/Image on /endoscope/image_raw; compressed: sensor_msgs/CompressedImage
    # (JPEG or PNG, image_transport's compressed transport) on /endoscope/image_raw/compressed.
    image_transport: raw
    # best_effort (matches every camera) | reliable (lost fragments repaired, for a lossy link
    # between hosts; needs a reliable camera publisher, e.g. edam replay --reliable-images).
    # Also the reliability of the partner stream (/endoscope/depth or the right view).
    image_reliability: best_effort
    model: models/endo_depth.onnx
    onnx:
      intra_threads: 1
      optimization_level: all
    mask_black_border: true
    stereo:                   # source: stereo (census + semi-global matching)
      num_disparities: 64     # Hamlyn 640x480, 5.4 mm baseline: 64 px is about 32 mm depth
      paths: five             # one pass, no volumes (OpenCV SGBM's default arrangement); eight: about 3x the time, abs_rel 0.0274 vs 0.0277 on Hamlyn
      lr_max_diff: 1.0
      uniqueness: 0.02
      speckle_max_size: 150   # defaults of the rest (census 9x7 sparse + gradient, p1 20, p2 200, three 3x3 median passes): bench/peers/README.md, Stereo
      band: 8                 # each pixel searches 8 disparities around what the 4x-reduced pair found there (tSGM); 0: one span per frame (about 1.25x the time, abs_rel 0.0001 better held out)
    on_demand: true           # once the tracker asks on /edam/depth_wanted, run only when asked
    max_rate_hz: 8.0          # keyframes need depth at most ~6 Hz; 0: as fast as the node can, always on the newest image
    status_period_s: 1.0
    worker_nice: 10           # the thread of the network (or matcher): with `edam launch --nice depth=0` only it yields to tracking

tracker:
  ros__parameters:
    map_frame: map
    camera_frame: endoscope_optical
    image_transport: raw      # raw | compressed (JPEG/PNG on /endoscope/image_raw/compressed), as for the depth node
    image_reliability: best_effort  # best_effort | reliable, as for the depth node
    publish_tf: true
    path_max_poses: 2000
    path_period_s: 0.5
    status_period_s: 1.0
    history_frames: 90
    trajectory_out: ""        # TUM file appended frame by frame; empty: none
    overload_skipped_fraction: 0.05  # /edam/status says "overloaded" past this share of images skipped in a status period...
    overload_busy_fraction: 0.9      # ... or past this share of the period spent tracking
    graph_worker_nice: 10     # the keyframe graph's worker thread runs this much nicer than tracking
    graph_reduce_above_depth_wait_ms: 250.0  # depth this late after its request: graph jobs run reduced (the CPU is short)
    graph_max_jobs_in_flight: 4       # graph jobs waiting with their pyramid; one made beyond that is placed by its tracked pose, unaligned (memory bound)
    transfer_late_depth: true         # late depth is moved into the newest tracked frame, the tracker's new keyframe
    transfer_late_depth_min_age_s: 0.4  # ... when it is at least this much older than that frame (a slow CPU)
    carry_keyframe_depth: true        # a keyframe is wanted and no depth has come yet: the keyframe's depth is carried into the newest frame tracked ok
    carry_keyframe_depth_after_s: 0.05 # ... after this long without it (the tracker's keyframe only; the map waits for measured depth)
    carry_keyframe_depth_repeat_s: 0.05 # ... and after a carry, the next no sooner than this (while depth still has not come)
    carry_keyframe_depth_min_in_view: 0.25 # ... when this share of the keyframe's depth lands in the frame's view (0.5 before: the carries a fast camera needs on a slow CPU were refused)
    carried_keyframes_in_graph: true  # ... and it goes to the keyframe graph (false: no worker job for it; measured worse at k = 120 on Hamlyn 350-599)
    carry_on_worker: true             # ... built on a thread of its own while tracking goes on (false: on the tracking thread, the next image waits)
    measured_keyframes_on_worker: true  # late depth's keyframe built there too, sent to the fusion when installed (false: on the tracking thread)
    keyframe_worker_nice: 5           # that thread's niceness relative to the tracker's (on a CPU too slow for the camera its jobs yield to tracking and depth)
    pace_depth_age_frames: 10.5       # depth arriving this many camera frames behind the newest image: the tracker sheds images so the depth network gets the CPU; 0: never
    pace_max_interval_frames: 2.5     # ... but tracks at least one image in this many frames (4.5 before session 26: 40 % fewer poses on a CPU 0.45 as fast)
    pace_min_tracking_load: 0.4       # ... and only while tracking every image would take this share of a CPU (late depth over a lossy link is not the CPU's)
    pace_min_depth_wait_frames: 4.0   # ... and the depth node takes this many frames to answer a request (a slow link delays depth, not its answer)
    tracker:
      levels: 3
      parallel: false         # one thread per frame: lower pose-latency p99 live than two (12 of 12 pairs; ARCHITECTURE.md)
      refine_late_keyframes: true  # late depth's frame re-aligned with its depth before it is the keyframe (revisit drift 140.8 -> 5.6 mm, Hamlyn 0-249 bounced); false: its photometric pose
      retry_from_last_pose: true   # a frame lost from the constant-velocity prediction is aligned again from the last pose (a camera that turns back; with the carry share below, frames lost 303 -> 70 in 36 runs with depth 20-45 frames late, Hamlyn 350-599 bounced); false: lost
      retry_degraded: true         # ... a degraded frame too, its retry taken only where its status is better (report bounce, depth 20-45 late: lost 70 -> 19); each degraded frame pays a second alignment
      graph:                  # keyframe pose graph (drift correction); see ARCHITECTURE.md
        enabled: true         # k = 120 consistency 7.6 mm vs 19.7 without (Hamlyn, network depth); false: off
        eviction: coverage    # a full store drops the newer of its two closest keyframes; oldest: a sliding window (revisits find no first-visit partner)
        place_candidates: 1   # an older keyframe that looks like the new one (thumbnail correlation >= 0.9) is aligned from the same view: closes loops the drifted poses cannot see; 0: off
        reduced_keeps_place: true  # a graph job run reduced (worker short of CPU) still aligns its place candidate (revisit drift with 2 in 3 jobs reduced 6.93 -> 5.09 mm, tune bounce); false: the previous keyframe only
        on_worker: true       # alignments + optimisation on a worker thread; corrected poses on /edam/keyframe_poses
        alignments_per_frame: 1   # (on_worker: false) spread a keyframe's alignments over the next frames
      keyframe:               # or: kind: fixed_interval, every: 2 (the original's -fr)
        kind: adaptive
        min_overlap: 0.7
        max_mean_flow_px: 20.0
        max_cost_growth: 2.0
        max_interval: 5

fusion:
  ros__parameters:
    map_frame: map
    tsdf:
      voxel_size_m: 0.001
      truncation_m: 0.005
      max_depth_m: 0.3
      max_weight: 64.0
    chunk_size_blocks: 4
    max_blocks: 30000         # memory bound (~170 MB of voxels); past it the least recently changed blocks go; 0: unbounded
    remesh_period_s: 0.3      # at least this long between re-meshes (0: after every keyframe)
    chunk_latency_target_s: 0.7  # a keyframe this old not yet meshed: re-meshes may come closer (half the node's time)
    marker_period_s: 1.0
    marker_max_triangles: 300000
    status_period_s: 1.0
    snapshot_path: ""         # e.g. out/map.edamsnap: written every snapshot_period_s, resumed at start
    snapshot_period_s: 5.0
    resume: true
    mesh_out: ""              # binary PLY written at exit
    output_dir: out
    reintegration:            # the map follows /edam/keyframe_poses (de-integrate, re-integrate)
      enabled: true
      reintegrations_per_s: 4.0   # budget; largest pose change first, at most 1 s of budget banked
      min_translation_m: 0.0005   # re-integrate a keyframe moved at least this far ...
      min_rotation_rad: 0.002     # ... or rotated this much from where it is fused
      max_keyframes: 150          # keyframes kept (1.5 MB each at 640x480); older ones stay as fused
    depth_refine:             # fit each keyframe's depth to the map's ray-cast depth before fusing it
      mode: off               # off | scale | scale_shift (on Hamlyn: fused abs_rel within 0.002 either way)
      min_pairs: 300          # fewer overlapping pixels: fuse the depth as received
      gate_rel: 0.15          # pixels disagreeing by more than this fraction are left out of the fit
      max_scale_change: 1.5   # a fitted scale beyond [1/1.5, 1.5] is refused
      max_shift_m: 0.01
