# Simulator, sensor models and dynamics randomization of the plant (sim_node and the robot
# emulator). SI units. Sources: MODEL.md sections 3, 5, 6 and 10, with the fixes of section 11.
/**:
  ros__parameters:
    sim:
      schema_version: 1
      timestep: 1.0e-4              # s, MuJoCo step (10 kHz)
      control_period: 2.0e-3        # s, one tick of the 500 Hz controller (whole substeps)
      integrator: Euler             # MuJoCo integrator (Euler or implicitfast)
      gravity: 9.81                 # m/s^2
      # Waveform sampling: 'substep' evaluates the drive signal every 0.1 ms (the robot
      # commutates at 10 kHz); 'control_hold' holds the value sampled at the tick start for the
      # whole 2 ms tick (the authors' simulator, MODEL.md 3.3).
      waveform_sampling: substep
      limit_timeconst: 2.0e-4       # s, solref of the joint stops (must be hard, MODEL.md 12.2)
      limit_impedance: [0.95, 0.99, 0.001]   # solimp of the joint stops
      ground:
        enabled: true
        height: 0.0                 # m, floor plane z in W
        timeconst: 4.0e-3           # s, contact solref time constant
        friction: 0.8               # sliding friction coefficient
      crash:
        max_tilt: 1.0               # rad; resting/landing on the base beyond this is a crash
        max_impact_speed: 1.0       # m/s; touching the floor faster than this is a crash
      divergence:
        max_speed: 50.0             # m/s, torso speed beyond which the run stops with an error
        max_rate: 500.0             # rad/s, body rate limit
        max_stroke_rate: 2000.0     # rad/s, wing stroke rate limit
      initial:
        position: [0.0, 0.0, 0.0]   # m, torso CoM in W; z 0 means resting on the floor
        rpy: [0.0, 0.0, 0.0]        # rad, Z-Y-X roll, pitch, yaw
        on_ground: true             # rest the base on the floor (position z is then ignored)
      command:
        # Commands outside these bounds are clamped (and counted); NaN/inf is an error.
        lower: [0.0, -3.0, -3.5, -0.15]   # u_z V, delta_v V, v_0 V, delta_sigma
        upper: [18.0, 3.0, 3.5, 0.15]
      actuation_noise:
        enabled: true
        std: [0.05, 0.02, 0.02, 0.002]    # per-tick Gaussian noise on the 4 channels
    sensors:
      schema_version: 1
      imu:
        period_substeps: 10         # 1 kHz
        gyro_noise_std: 0.05236     # rad/s per sample (3 deg/s)
        gyro_bias_std: [0.02, 0.03, 0.015]   # rad/s, drawn per run
        accel_noise_std: 0.5        # m/s^2 per sample
        accel_bias_std: [0.0, 0.0, 0.0]      # m/s^2, drawn per run
        # 'physical': specific force R_WB^T (a - g) at the IMU (a real IMU);
        # 'flappy': gravity-free body-frame acceleration (the authors' simulator, MODEL.md 6.1).
        accel_model: physical
        # 'mean': each gyro and accelerometer sample is the mean of the 10 plant substeps of
        # its period, the oversample-and-decimate filter of a MEMS IMU; its nulls at 1, 2, ...
        # kHz are the frequencies that alias to DC. 'none' point-samples the substep (the
        # authors' simulator): the wingbeat's wing-stop impulses then alias into the 0-5 Hz
        # band, 0.7-1 m/s^2 of slowly wandering accelerometer error in hover, and a 0.5 s
        # mocap dropout dead-reckoned 75-130 mm off (10-15 mm with 'mean').
        anti_alias: mean
      mag:
        period_substeps: 10         # 1 kHz
        field_world: [2.0e-5, 0.0, -4.8e-5]  # T, Earth field in W (x north, z up)
        noise_std: 5.0e-7           # T per sample
        hard_iron_std: 2.0e-7       # T, per-run residual hard-iron offset after calibration
      mocap:
        period_substeps: 50         # 200 Hz
        latency_samples: 5          # whole mocap periods between capture and delivery (25 ms)
        position_noise_std: 1.0e-4  # m
        angle_noise_std: 0.005      # rad, per Z-Y-X angle
        dropout_probability: 0.0    # per sample, i.i.d.
    randomization:
      schema_version: 1
      enabled: true
      stroke_stiffness_std: 0.07    # relative, N(1, std) factor per side
      rotate_limit_std: 0.07        # relative, N(1, std) factor per limit (4 draws)
      stroke_mid_std: 0.05          # rad, absolute N(0, std) rest position per side
      mass_std: 0.10                # relative, one N(1, std) factor per body (mass and inertia)
      resistance_std: 0.10          # relative, R * (1 + |N(0, std)|) per motor (only increases)

# The sim_node process (flapping_flight's ROS shell over the plant).
sim_node:
  ros__parameters:
    node:
      mode: lockstep              # lockstep (same seed, same results) | realtime (wall-paced)
      pipeline: true              # lockstep: the command of tick k answers the data up to t_(k-1)
      seed: 0                     # seed of the randomized vehicle, biases and noise
      randomize: true             # dynamics randomization at reset
      sensor_noise: true
      start_delay: 1.0            # s wall, wait after the controller is seen before the first tick
      command_timeout: 2.0        # s wall; lockstep gives up waiting for a command after this
      command_loss: motors_off    # what the plant gets when commands stop: hold | motors_off
      realtime_stale: 0.05        # s sim; realtime: a newest command older than this is lost
      wing_state_substeps: 10     # publish sim/wing_state every this many substeps (1 kHz)
      diagnostics_period: 1.0     # s sim
