# Fixed: an infinite camera height passed the > 0 check, and camera_height scaling would
# multiply every forecast by an infinite factor. Now refused: finite and > 0.
/**:
  ros__parameters:
    scale_mode: camera_height
    camera_height_m: .inf
