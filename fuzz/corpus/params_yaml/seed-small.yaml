/**:
  ros__parameters:
    use_sim_time: true
    status_period_s: 0.5
fusion:
  ros__parameters:
    tsdf.voxel_size_m: 0.004
    snapshot_period_s: 2.0
