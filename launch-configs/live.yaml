# defnet on a live camera: `defnet node --params launch-configs/live.yaml`.
# Inputs: a camera driver (image + camera_info). The node computes the optical flow itself
# (flow.source builtin); with an optical-flow node (32FC2, t-1 -> t) set flow.source: topic.
# Every key is optional; `defnet node --params FILE --print-params` lists them all.
defnet:
  ros__parameters:
    weights: builtin   # the shipped networks, compiled in; or a folder, relative to this file
    device: auto            # cuda when available, else cpu
    precision: f32          # bf16 on CUDA, or on a CPU with native bf16 (`defnet info`; emulated it is far slower); f16 on CUDA only
    cpu_threads: 1          # libtorch CPU threads (0: one per core); 1 halved latency on 2 cores
    horizons: [5, 10]
    output_resolution: camera
    scale_mode: auto        # the shipped weights are odometry-trained: metres
    camera_height_m: 1.65   # used by scale_mode camera_height
    sync_tolerance_ms: 5.0
    max_queue: 4            # a live node prefers fresh forecasts over completeness
    flow:
      source: builtin       # topic: subscribe to topics.flow instead
      publish: false        # true: also publish the computed flow on topics.flow
      preset: medium        # DIS preset: ultrafast, fast or medium (README: error and time)
      working_width: 512    # wider images are shrunk to this before DIS
    points:
      enabled: true         # sensor_msgs/PointCloud2 on /defnet/points/k<k>, for costmaps
      stride: 4             # every 4th row and column: 1242x375 gives at most 29k points
      max_depth: 80.0       # metres; the sky (+inf) is never a point
    topics:
      image: /camera/image_raw
      flow: /camera/flow
      camera_info: /camera/camera_info
    qos:
      input: sensor_data
      output: reliable      # RViz2, ros2 topic echo (reliable) and sensor-data readers all match
      depth: 5
    discovery:
      range: localhost      # only this host; set subnet to reach other machines
      domain_id: 0
    security:               # DDS Security (SROS2); ROS_SECURITY_* override these
      enabled: false
      keystore: null        # defnet security create-keystore DIR, relative to this file
      enclave: /defnet
    ipc:
      enabled: true
      buffer: 4
