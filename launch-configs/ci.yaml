# defnet in CI and in the test suite: CPU, f32, the shipped weights, loopback-only discovery,
# every frame kept (deep queue), model-size outputs. Tests may override single keys.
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
    discovery:
      range: localhost
      domain_id: 0
    ipc:
      enabled: true
