# ci.yaml for a camera-only stack: the node computes optical flow from consecutive images
# (OpenCV DIS, `flow.*` defaults) and subscribes to no flow topic. The camera-only golden
# replay (bags/golden/sample_builtin_flow_forecasts.mcap) uses it.
defnet:
  ros__parameters:
    weights: builtin   # the shipped networks, compiled in; or a folder, relative to this file
    device: cpu
    precision: f32
    horizons: [5, 10]
    output_resolution: model
    scale_mode: auto
    sync_tolerance_ms: 5.0
    max_queue: 64
    diagnostics_period_s: 1.0
    flow:
      source: builtin
    discovery:
      range: localhost
      domain_id: 0
    ipc:
      enabled: true
