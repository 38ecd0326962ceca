# Onboard flight stack: MARG attitude fusion, position fusion and the robust adaptive controller.
# ROS 2 parameter-file form; the nodes and the offline tools (flapping_flight.config) read it.
# SI units. Sources: MODEL.md sections 7 and 8 (the paper's section II as restated there).
marg_fusion_node:
  ros__parameters:
    marg:
      schema_version: 1
      # Wingbeat prefilter: a boxcar over whole wingbeat periods (1/f, f = vehicle.yaml
      # vehicle.drive.frequency), zero gain at the wingbeat and every harmonic.
      prefilter_wingbeats: 1          # wingbeats; design choice (delay 1/(2f) = 15 ms)
      declination: 0.0                # rad; world +x is magnetic north (ARCHITECTURE.md frames)
      # Mahony PI gains per channel (tilt from the accelerometer, heading from the magnetometer).
      # Tuned on the synthetic hover of test/estimation_synthetic.py (sensor model of sim.yaml).
      tilt_gain: 1.0                  # 1/s; correction bandwidth ~0.16 Hz, far below the wingbeat
      tilt_bias_gain: 0.5             # 1/s^2; PI zeta = kp / (2 sqrt(ki)) ~ 0.7
      heading_gain: 1.0               # 1/s
      heading_bias_gain: 0.5          # 1/s^2
      fast_tilt_gain: 5.0             # 1/s; fast phase (after reset, a gap or a held large error)
      fast_tilt_bias_gain: 4.0        # 1/s^2; zeta ~ 1.25, learns the per-run gyro bias in seconds
      fast_heading_gain: 5.0          # 1/s
      fast_heading_bias_gain: 4.0     # 1/s^2
      fast_duration: 5.0              # s; fast gains fade linearly into the nominal ones
      large_error_threshold: 0.35     # rad (20 deg) of tilt or heading error ...
      large_error_persistence: 0.5    # s ... held this long restarts the fast phase (not a maneuver)
      # Anti-windup: an error beyond this enters the bias integrator clipped to this size.
      # (A hard freeze above 0.05 rad trapped runs whose unlearned bias, per-run up to 3 sigma
      # = 0.09 rad/s plus the wingbeat's rectified coning rate, holds the nominal-gain error
      # |rate error| / tilt_gain above it: 3-4 deg of pitch error for the whole flight.)
      bias_clip_error: 0.05           # rad
      gyro_bias_limit: 0.2            # rad/s; > 6 sigma of the per-run bias (sim.yaml 0.03)
      accel_gate: 0.2                 # -; |mean f| outside g (1 +- 0.2) pauses the tilt correction
      mag_min_horizontal: 0.1         # -; horizontal share of the field (Earth: ~0.38, sim.yaml)
      # Full scale of a typical MEMS MARG unit (ICM-20948: 2000 deg/s, 16 g, 4900 uT);
      # position_fusion reads accel_range from here too.
      gyro_range: 34.9                # rad/s
      accel_range: 156.9              # m/s^2
      mag_range: 4.9e-3               # T
      max_sample_gap: 0.05            # s; 50 IMU periods at 1 kHz; longer is a gap, not integrated
      imu_timeout: 0.02               # s; no IMU sample this long -> unhealthy

position_fusion_node:
  ros__parameters:
    position_fusion:
      schema_version: 1
      # Noise model (continuous time), per world axis x, y, z. The accelerometer's white noise
      # alone is 0.5 m/s^2 at 1 kHz = 0.0158 m/s^2/sqrt(Hz) (sim.yaml), but in flight the
      # per-tick input error is dominated by the wingbeat: the torso's acceleration (std 28, 4
      # and 9 m/s^2 in x, y, z at 34 Hz and harmonics, with impulses at the wing-rotation stops)
      # sampled at 1 kHz aliases into the band. Measured in closed-loop hover on the MuJoCo
      # plant (input minus the true tick-mean acceleration, Welch PSD, 2-100 Hz): 0.12-0.25,
      # 0.10-0.23, 0.34-0.38 m/s^2/sqrt(Hz). With 0.02 the filter was ~15x over-confident: the
      # innovation gate rejected most captures and re-locked (hover z error 51 mm RMS).
      # (Measured on point samples of the plant, before sim.yaml imu.anti_alias 'mean'; the
      # decimated samples take the aliased wander out of the 0-5 Hz band the filter integrates,
      # and these densities stay a safe upper bound.)
      accel_noise_density: [0.25, 0.2, 0.4]     # m/s^2/sqrt(Hz); measured (above)
      bias_random_walk: [0.1, 0.1, 0.05]        # m/s^2/sqrt(s); tilt leak g*dtheta moves in x, y
      mocap_position_std: 1.0e-4      # m; VICON, MODEL.md 6.2
      initial_position_std: 0.2       # m; prior of a position given to reset
      initial_velocity_std: 0.5       # m/s
      initial_bias_std: 0.5           # m/s^2; ~3 deg of tilt error times g
      bias_limit: 3.0                 # m/s^2
      innovation_gate: 30.0           # NIS, chi-square 3 dof (p ~ 1e-6 under the model)
      max_consecutive_outliers: 20    # captures (0.1 s at 200 Hz), then re-lock onto mocap
      mocap_timeout: 0.1              # s of mocap age (25 ms latency included) -> unhealthy
      input_buffer_size: 64           # ticks; 128 ms at 500 Hz, > the 25 ms mocap latency
      max_tick_dt: 0.02               # s; a longer tick coasts (counted)
      position_bound: 20.0            # m; flight volume bound for a mocap coordinate
      quat_norm_tolerance: 0.01       # -; a fused attitude further from unit norm is rejected

controller_node:
  ros__parameters:
    controller:
      schema_version: 1
      arc:
        # Adaptive robust controller, MODEL.md 8.1-8.5 (the authors' arc_xy_arc_z.py values).
        # Derived gains (h, eps, Gamma = gamma W^2, k_s1, filter alphas) are computed in code.
        # gravity (phi_z = [-(g + d2z_eq), ...]) is sim.yaml sim.gravity, injected by the loader.
        max_dt: 0.02                        # s; 10 ticks; a longer (or non-positive) step is rejected
        output_lower: [0.0, -2.0, -2.5, -0.15]   # V, V, V, -; ARC output clip (MODEL.md 3.4)
        output_upper: [18.0, 2.0, 2.5, 0.15]     # V, V, V, -
        force_map:                          # MODEL.md 8.1 (paper eq. 2)
          k_fz: 0.0165                      # N/V; F_z = k_fz (u_z - v_s)
          v_s: 2.5115                       # V; starting voltage
          k_t: [0.9068e-3, 0.3199e-3, 1.8401e-3]   # N m/V, N m/V, N m; K_phi, K_theta, K_psi
          mass_nominal: 0.012               # kg; m in omega_eq (MODEL.md 8.4; not the adapted m)
          inertia: [5000.0e-9, 3500.0e-9, 1800.0e-9]   # kg m^2; only in the B12 regressor terms
        filters:                            # first-order low-passes, MODEL.md 8.2
          position_cutoff: 2.0              # Hz; x, y, z, their velocities and raw d2z/dt2
          attitude_cutoff: 20.0             # Hz; roll, pitch
          yaw_cutoff: 20.0                  # Hz
          rate_cutoff: [20.0, 20.0, 20.0]   # Hz; gyro x, y, z
        altitude:                           # MODEL.md 8.3; theta_z = [m, 1, d_z]
          k_1z: 1.5                         # 1/s; s_z = e_z_dot + k_1z e_z
          k_s1z: 0.10                       # N s/m
          k_eq: 1.0                         # 1/s; eps_z = 2 h_z / (4 k_eq - k_1z) = 0.092
          h_margin: 0.01                    # N; h_z = sum(theta_max - theta_min) + this = 0.115
          gamma: 5.5343                     # -; the authors' hard-coded gamma_z
          w: [0.029, 0.0, 0.098]            # -; W_z, Gamma_z = gamma W_z^2
          theta_initial: [0.012, 1.0, 0.0001]   # kg, -, N
          theta_min: [0.011, 1.0, -0.049]       # kg, -, N
          theta_max: [0.018, 1.0, 0.049]        # kg, -, N
          r33_floor: 0.05                   # -; |R33| floor in u_z = .../(R33 K_Fz) (ours; > 87 deg)
        lateral:                            # MODEL.md 8.4; gains on (e_a, e_v, e_p)
          # Ours: (s + a)^3 = s^3 + 3a s^2 + 3a^2 s + a^3, a = 5 (x) and 6 (y) rad/s. The
          # authors' x gains [20, 40, 120] place a pole pair at -0.7 +- 2.4j (zeta 0.28) and y's
          # [10, 40, 100] at -1.9 +- 4.0j (zeta 0.48): on the escape's 0.21 m setpoint jump x
          # overshot by ~100 mm and y drifted 50-120 mm, and no controller-alone escape held
          # the 70 mm ball (0/12 with the anti-windup clip below, vs 22/24 with these; sweep
          # of a = 4-8 in the issue 6 report; x slower than y so the turn ends first).
          jerk_gains_x: [15.0, 75.0, 125.0]   # 1/s, 1/s^2, 1/s^3 ("pitch" gains)
          jerk_gains_y: [18.0, 108.0, 216.0]  # 1/s, 1/s^2, 1/s^3 ("roll" gains)
          jerk_gains_z: [2.0, 4.0, 10.0]      # not Hurwitz (B11); z is held by the altitude ARC
          thrust_floor: 0.01                # N; B10 floor of F_z in m / F_z (~8 % of hover thrust)
          blind_level_gain: 5.0             # 1/s; levelling when flying without position (ours)
        heading:
          lambda_psi: 400.0                 # 1/s; omega_z,eq = r_ref - lambda_psi e_psi
        attitude:                           # MODEL.md 8.4 table; roll, pitch, yaw
          # Half the authors' [0.7, 0.9, 0.001]: on the MuJoCo plant the torque per command unit
          # is 1.2x (roll), 1.8x (pitch), 1.7x (yaw) the force map's (MODEL.md 12.2) and the
          # command acts two ticks late (pipelined graph); with the authors' values the roll
          # loop limit-cycles at 12 Hz (delta_v std 1.7 V of the 2 V clip) and yaw at 22 Hz.
          # Yaw 0.0002: with the yaw trim range doubled below, h_yaw (and u_s2's gain) grows,
          # so k_s1 drops to keep the yaw loop gain k_s1 + h^2 / (4 eps) at 1.4e-6 N m s.
          k_s1_per_gain: [0.35, 0.45, 0.0002]  # V s/rad, V s/rad, s/rad; k_s1 = this * K_T
          eps: [0.1, 0.1, 0.1]              # -
          h_margin: 0.2e-3                  # N m; h = (tau span) + (d span) + this
          k_eq: [0.05, 0.05, 0.001]         # -; k_i = k_eq^2 / (4 zeta^2)
          damping_ratio: 0.707              # -; zeta
          w_tau: [1.4e-3, 0.5e-3, 0.3e-3]   # N m; gamma = k_i / (W_tau^2 + W_d^2)
          w_d: [1.0e-3, 0.5e-3, 0.04e-3]    # N m
          tau_initial: [0.0, 0.0, 0.0]      # N m; torque trims tau_0: this plant's nominal ~0 (MODEL.md 12.2; Flappy: -0.2788e-3, 0.1009e-3, 0.099e-3, the real robot)
          # Yaw +-0.2e-3 (the authors': +-0.1e-3): the randomized rotate limits (MODEL.md 10)
          # need up to ~0.1 of split cycle of yaw trim; with +-0.1e-3 (0.054) one vehicle in
          # four never held its heading within 15 deg, and was rejected before the escape.
          tau_min: [-0.7e-3, -0.25e-3, -0.2e-3]            # N m
          tau_max: [0.7e-3, 0.25e-3, 0.2e-3]               # N m
          d_initial: [0.0, 0.0, 0.0]                       # N m; disturbances d
          d_min: [-0.5e-3, -0.25e-3, -0.02e-3]             # N m
          d_max: [0.5e-3, 0.25e-3, 0.02e-3]                # N m
          # Ours: the sliding variable entering theta_dot = Gamma phi s is clipped to this, so a
          # large deliberate error does not wind the trims up. The 180 deg escape turn holds
          # s_yaw ~ lambda_psi e_psi ~ 1250 rad/s for 0.4 s, which without the clip drives
          # tau_z0 to its bound and leaves the heading 10-35 deg past the target for seconds.
          # Yaw: lambda_psi x 15 deg. (A freeze while the output is clipped instead biased the
          # pitch trim of vehicles whose V_0 trim sits near its clip: 20-80 mm hover offsets.)
          adaptation_s_limit: [1000.0, 1000.0, 105.0]        # rad/s
        residual:                           # MODEL.md 9.2: clip of ARC + residual
          lower: [0.0, -3.0, -3.5, -0.15]   # V, V, V, -
          upper: [18.0, 3.0, 3.5, 0.15]     # V, V, V, -
          max_age: 0.006                    # s; 3 ticks; an older (or newer) residual is dropped
        options:                            # MODEL.md 11; false = fixed, true = as the authors
          flappy_r12_bug: false             # B1
          flappy_yaw_filter_wrapped: false  # B9 (we unwrap before filtering)
          flappy_heading_error_unwrapped: false   # B9 (we wrap e_psi)
          flappy_thrust_unfloored: false    # B10 (we floor F_z)
          flappy_filters_start_at_zero: false     # B3-like (we start at the first sample)
          regressor_model_terms: false      # B12: false = zeroed, as the authors run it
          lateral_mass_adapted: false       # false = nominal mass in omega_eq, as the authors
      supervisor:                           # ours (issue 4)
        nominal_dt: 0.002                   # s; first tick; the 500 Hz period
        max_tilt: 0.7                       # rad (40 deg); beyond it outside a maneuver: motors off
        tilt_check_in_maneuver: false       # the escape maneuver tilts on purpose
        nonfinite_attitude_ticks: 5         # ticks (10 ms) bridged, then failsafe
        nonfinite_position_ticks: 25        # ticks (50 ms) bridged, then blind landing
        position_unhealthy_grace: 0.9       # s; + position_fusion mocap_timeout 0.1 s = 1 s of loss
        emergency_descent_speed: 0.15       # m/s
        emergency_touchdown_margin: 1.0     # s after the blind descent reaches the ground
        ground_altitude: 0.0                # m; CoM on the floor (sim.yaml sim.initial z 0)
      reference:
        altitude_step:                      # MODEL.md 8.3 (tau 1.5 s, tau_v 0.05 s) + envelope
          time_constant: 1.5                # s
          velocity_time_constant: 0.05      # s
          max_rate: 0.2                     # m/s; bounded rate (ours)
          envelope_initial: 0.02            # m; prescribed |z - z_r| bound at the step (ours)
          envelope_final: 0.005             # m
          envelope_time_constant: 1.5       # s
        waypoint:                           # fourth-order critically damped filter (ours)
          settling_time: 1.0                # s; 2 % settling of a step (omega = 9.08 rad/s)
          settling_fraction: 0.02           # -
        sequencer:                          # takeoff -> hover -> land (issue 4)
          hover_altitude: 0.4               # m, W z
          hover_duration: 11.0              # s
          climb_speed: 0.2                  # m/s
          descent_speed: 0.1                # m/s
          transit_speed: 0.2                # m/s
          arrival_tolerance: 0.002          # m
          touchdown_error: 0.01             # m; motors off under 10 mm on every axis
          touchdown_speed: 0.15             # m/s; of the 2 Hz-filtered estimate (still settling at contact)
          touchdown_hold: 0.05              # s; short: a robot left thrusting on its base skids (~0.1 m/s)
          touchdown_timeout: 2.0            # s
        figure8:                            # x = 0.2 sin(2 pi t / 10), y = 0.1 sin(4 pi t / 10)
          amplitude: [0.2, 0.1]             # m
          period: 10.0                      # s
          altitude: 0.4                     # m
          center: [0.0, 0.0]                # m
          yaw: 0.0                          # rad
          laps: 1                           # -
          ramp_time: 2.0                    # s; speed-up / slow-down of the time warp (ours)

# Scripted flights of issue 4 (flapping_flight.missions; `flapping-flight fly`, the ROS demo).
flight_missions:
  ros__parameters:
    missions:
      schema_version: 1
      times:
        ground_wait: 2.0              # s; MARG alignment + fast phase learns the gyro bias (ours)
        takeoff_timeout: 5.0          # s; no healthy estimate by then: the mission fails
        pre_hover: 2.0                # s; hover after the takeoff before a trajectory (ours)
        post_hover: 3.0               # s; hover after a trajectory before the landing (ours)
        landing_timeout: 15.0         # s; > 0.4 m / 0.1 m/s descent + settling + touchdown hold
      step:                           # altitude steps around the 0.4 m hover (ours; MODEL.md 8.3)
        altitudes: [0.5, 0.3, 0.4]    # m, W z; steps of +0.1, -0.2, +0.1 m
        dwell: 5.0                    # s; > 3 time constants of the 1.5 s step filter
