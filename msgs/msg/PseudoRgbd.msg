# A colour frame with the depth the depth network estimated for it (pseudo-RGBD).
# color, depth and camera_info share header.stamp and header.frame_id (the camera optical frame).

std_msgs/Header header

# The colour image the depth was estimated from (rgb8, bgr8 or mono8).
sensor_msgs/Image color

# Depth in metres, encoding 32FC1, NaN where invalid (REP 118), same size as color.
sensor_msgs/Image depth

# The camera of both images.
sensor_msgs/CameraInfo camera_info

# Seconds the depth network took for this frame (diagnostics).
float32 inference_duration_s
