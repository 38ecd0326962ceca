# `flapping-flight demo` (make demo): phases and bounded waits. Not a node's parameter file.
/**:
  ros__parameters:
    demo:
      schema_version: 1
      hover_altitude: 0.3         # m; the demo hovers at 0.3 m (issue 9)
      hover_before_trigger: 3.0   # s sim; hover before calling escape/trigger
      hover_after_escape: 3.0     # s sim; hover at the new point (covers the 3 s settle window)
      trigger_timeout: 10.0       # s sim; escape/trigger retried while the hover is not stable
      trigger_retry: 0.5          # s sim between two calls
      escape_timeout: 4.0         # s sim; the policy disarms on completion or after its episode
      takeoff_timeout: 15.0       # s sim; from takeoff accepted to HOVER
      land_timeout: 15.0          # s sim; from the land call to motors off
      startup_timeout: 60.0       # s wall; graph up and estimators aligned
      shutdown_timeout: 20.0      # s wall; graph stopped and bag closed
      stall_timeout: 20.0         # s wall without sim-time progress
      realtime_max_late_pct: 1.0  # %; --realtime takes off once the plant is this punctual
