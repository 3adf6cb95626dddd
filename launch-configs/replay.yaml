# defnet replaying bags (`defnet replay BAG --params launch-configs/replay.yaml --out OUT.mcap`,
# or `defnet node` fed by `ros2 bag play`): the shipped weights, CPU, model-size outputs.
# Every key is optional; `defnet node --params FILE --print-params` lists them all, defaults
# filled in. Built into the binary as `defnet replay`'s default params.
defnet:
  ros__parameters:
    weights: builtin   # the shipped networks, compiled in; or a folder, relative to this file
    device: auto
    precision: f32
    cpu_threads: 0          # replay runs alone: libtorch's default, one thread per core
    horizons: [5, 10]
    output_resolution: model
    scale_mode: auto
    sync_tolerance_ms: 5.0
    max_queue: 8
    diagnostics_period_s: 1.0
    discovery:
      range: localhost
      domain_id: 0
