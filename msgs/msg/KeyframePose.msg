# One keyframe's pose, as the tracker's keyframe graph has it now.

# The keyframe (edam_msgs/Keyframe keyframe_id).
uint32 keyframe_id

# map_from_camera (T_wc), metres (REP 103).
geometry_msgs/Pose pose
