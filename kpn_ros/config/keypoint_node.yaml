# Every parameter of the kpn_ros keypoint node, with its default (docs/ros.md).
#   ros2 run kpn_ros keypoint_node --ros-args --params-file PREFIX/share/kpn_ros/config/keypoint_node.yaml
# Generated from kpn_ros/config.py (PARAMETERS): python -m kpn_ros.config > kpn_ros/config/keypoint_node.yaml
"/**":
  ros__parameters:
    # model file (.safetensors) or run directory; empty: the model shipped with kpn_core
    model: ""
    # torch device: cpu, cuda or cuda:N
    device: "cpu"
    # inference path of kpn_core.fast: auto, fp32, fp32-fast, bf16, onnx
    precision: "auto"
    # orientation flag from the O-Net's points averaged with the mirrored crop's: fewer flips from a noisy
    # O-Net, twice its cost (not with precision onnx; docs/usage.md)
    onet_mirror: false
    # torch CPU threads; 0: torch's default with one worker, the cores shared out between several
    num_threads: 0
    # frames processed at once, each on its own thread, outputs in input order (2: the shipped 64 px model gives
    # 29-30 Hz of 30 on 2 cores, one worker 20-28; docs/ros.md)
    workers: 2
    # object region given to the network: center (largest centred square), full (whole frame, resized without
    # keeping the aspect ratio) or x0,y0,w,h in input pixels
    crop: "center"
    # relative_pose is from this frame to the current one: previous | first (first: the first confident frame
    # after start or ~/reset_reference) (dynamic)
    reference: "previous"
    # image transport: raw subscribes to image (sensor_msgs/Image), compressed to <resolved image
    # topic>/compressed (sensor_msgs/CompressedImage); never both
    transport: "raw"
    # intrinsics from CameraInfo K (raw image) or P (rectified image)
    camera_info_matrix: "k"
    # no relative_pose or object_pose below this confidence (0-1); negative: the model's own threshold
    # (Detector.confidence_threshold) (dynamic)
    min_confidence: -1.0
    # no relative_pose or object_pose when the orientation flag's score (the probability that it is right,
    # 0.5-1) is below this; 0: the confidence alone gates (what 0.8 holds back: docs/ros.md) (dynamic)
    min_flag_score: 0.0
    # images whose shorter side is below this many pixels are rejected
    min_image_size: 32
    # seconds: a frame stamped this much before the last processed one means the clock restarted (bag loop,
    # simulation reset): the reference is reset and the frame processed; an older frame within it is dropped as
    # out of order
    time_jump_threshold: 1.0
    # /diagnostics turns WARN when this share (0-1) of the camera's frames, estimated from the stamps, never
    # arrived
    loss_warn_share: 0.1
    # publish visualization_msgs/MarkerArray on markers (dynamic)
    publish_markers: true
    # longest side of the real object in metres: points and poses are published in metres; 0 keeps the model's
    # units (the canonical object's longest side is 2)
    object_size: 0.0
    # sphere size in output units; 0: 3% of the median keypoint depth (dynamic)
    marker_diameter: 0.0
    # seconds between /diagnostics messages
    diagnostics_period: 1.0
    # configure and activate at start (false: wait for the lifecycle services)
    autostart: true
    image_qos:
      # reliability of the image, image/compressed and camera_info subscriptions (best_effort matches every
      # publisher)
      reliability: "best_effort"
      # history depth of the input subscriptions (1: only the newest frame waits)
      depth: 1
    output_qos:
      # reliability of the output publishers
      reliability: "reliable"
      # history depth of the output publishers
      depth: 10
