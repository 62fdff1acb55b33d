# A keyframe the tracker created: its pose in the map and its pseudo-RGBD frame.

std_msgs/Header header

# Increasing keyframe number; a tracker reset restarts it at 0 and increments map_epoch.
uint32 keyframe_id

# Incremented on every tracker reset or re-initialisation: keyframes of different epochs are
# in different map frames.
uint32 map_epoch

# map_from_camera (T_wc), metres (REP 103).
geometry_msgs/Pose pose

# The frame: colour, 32FC1 depth in metres, camera.
PseudoRgbd frame

# Tracking status when the keyframe was made: 0 ok, 1 degraded, 2 lost / re-anchored.
uint8 STATUS_OK=0
uint8 STATUS_DEGRADED=1
uint8 STATUS_REANCHORED=2
uint8 status
