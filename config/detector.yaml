# detector_node parameters and their defaults (the node declares the same, with
# descriptions and ranges). Use: ros2 run pedmtl_ros detector_node --ros-args
#   --params-file install/pedmtl_ros/share/pedmtl_ros/config/detector.yaml
/**:
  ros__parameters:
    # safetensors checkpoint; empty = the shipped demo weights
    checkpoint: ''
    # torch device: cpu or cuda
    device: 'cpu'
    # camera image topic (compressed adds /compressed)
    input_topic: '/camera/image_raw'
    # raw = sensor_msgs/Image, compressed = sensor_msgs/CompressedImage
    transport: 'raw'
    # sensor_msgs/CameraInfo for intrinsics; empty = use the fx/fy/cx/cy parameters
    camera_info_topic: '/camera/camera_info'
    # input QoS reliability (keep last 10)
    reliability: 'best_effort'
    # minimum detection score
    conf_threshold: 0.25
    # NMS IoU threshold (1.0 disables suppression)
    nms_threshold: 0.45
    # p_cross at or above which intent is crossing
    intent_threshold: 0.5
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
    # frames per second sampled by stamp; 0 = the training rate of the checkpoint (other rates change what the window means)
    processing_rate: 0.0
    # fold batch norm into the convs, run the detector channels-last (on the CPU through oneDNN, its weights prepacked once and the leaky ReLU fused; the startup log gives the count) and the ConvLSTM's convolutions (its cells' and its readout) prepacked the same way (without oneDNN: the ConvLSTM in the layout warm-up timed faster) with each cell's tanh run as a sigmoid, and compute the first ConvLSTM projection of each frame once, and advance the windows under way a step each per frame, in batches, instead of recomputing the frame's window (equal to the reference within 1e-4)
    optimize: true
    # with optimize: the detector arithmetic, fp32 (the reference) or bf16 (bfloat16, on the matrix units of CPUs with AMX: about 40% less time a frame there; refused at startup where oneDNN has no bfloat16; detections within its rounding)
    precision: 'fp32'
    # with optimize: once a frame is out, run the steps of the windows under way in the background, so a frame waits for one step (the same arithmetic; the work moves into the idle time between frames); a frame that comes while they have long to run runs its trunk beside them, and while frames come back to back the windows roll inline instead
    lookahead: true
    # decode a compressed JPEG at 1/2, 1/4 or 1/8 of its size where that still covers the network input (faster for large images; boxes stay in its own pixels)
    reduced_decode: true
    # largest accepted image width or height
    max_image_side: 8192
    # seconds between repeated warnings of one kind
    warn_throttle_s: 5.0
    # seconds without input before diagnostics report stale input
    stale_after_s: 1.0
