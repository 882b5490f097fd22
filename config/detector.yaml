# detector_node parameters and their defaults (the node declares the same, with
# descriptions and ranges). Use: ros2 run pedmtl_ros detector_node --ros-args
#   --params-file install/pedmtl_ros/share/pedmtl_ros/config/detector.yaml
/**:
  ros__parameters:
    # configure and activate at startup; false waits for a lifecycle manager
    autostart: true
    # safetensors checkpoint; empty = the shipped demo weights
    checkpoint: ''
    # torch device
    device: 'cpu'
    # camera image topic; the compressed transport adds /compressed
    input_topic: 'camera/image_raw'
    # auto = whichever of raw and compressed arrives first
    transport: 'auto'
    # sensor_msgs/CameraInfo for intrinsics; empty = the fx/fy/cx/cy parameters
    camera_info_topic: 'camera/camera_info'
    # input QoS reliability (keep last 10)
    reliability: 'best_effort'
    # minimum detection score
    conf_threshold: 0.25
    # NMS IoU threshold (1.0 disables suppression)
    nms_threshold: 0.45
    # p_cross at or above which intent is crossing
    intent_threshold: 0.5
    # longest gap between frames that keeps the intention window; a longer one resets it
    max_gap_s: 0.5
    # camera height above the ground in metres
    camera_height: 1.27
    # camera pitch in degrees, negative = down (PIE)
    camera_pitch: -10.0
    # focal length x in pixels at 1920x1080 (without CameraInfo)
    fx: 1004.8374471951423
    # focal length y in pixels at 1920x1080
    fy: 1004.3912782107128
    # principal point x in pixels at 1920x1080
    cx: 960.1025514993675
    # principal point y in pixels at 1920x1080
    cy: 573.5538287373604
    # frames per second taken by stamp; 0 = the checkpoint's training rate
    processing_rate: 0.0
    # the optimized CPU path (folded, prepacked, rolling windows); equal to the reference within 1e-4
    optimize: true
    # with optimize: the detector in fp32, or bf16 on CPUs with AMX or AVX-512 BF16
    precision: 'fp32'
    # with optimize: advance the windows under way between frames, off the latency path
    lookahead: true
    # decode a large JPEG at 1/2, 1/4 or 1/8 where that still covers the network input
    reduced_decode: true
    # largest accepted image width or height
    max_image_side: 8192
    # seconds between repeated warnings of one kind
    warn_throttle_s: 5.0
    # seconds without input before diagnostics report stale input
    stale_after_s: 1.0
