# Fixed: accepted before (only > 0 was checked); replay divided by the period in ns, which
# rounds to 0 here: a division-by-zero panic. Now refused: diagnostics_period_s in [0.001, 3600].
/**:
  ros__parameters:
    diagnostics_period_s: 1.0e-12
