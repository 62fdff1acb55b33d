# Keyframe poses the tracker's keyframe graph moved (drift correction): each entry replaces
# the pose of that keyframe, as sent in its edam_msgs/Keyframe or in an earlier update. Only
# keyframes that moved since their last pose was sent are listed.

std_msgs/Header header

# The map the keyframes belong to (edam_msgs/Keyframe map_epoch).
uint32 map_epoch

KeyframePose[] poses
