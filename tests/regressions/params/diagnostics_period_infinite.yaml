# Fixed: accepted before; the live node's Duration::from_secs_f64(inf) panicked at start.
/**:
  ros__parameters:
    diagnostics_period_s: .inf
