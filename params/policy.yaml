# Escape maneuver (issue 6): the residual policy's observation/action spec, the task (trigger,
# completion, success), reward, terminations, the converged-hover check, DDPG training and
# evaluation. ROS 2 parameter-file form; `policy.config` reads it (policy_node reads the `policy`
# section). SI units, angles in rad. Sources: MODEL.md sections 9-11, the paper (Fei, Tu, Zhang,
# Deng), issue 6. Numbers that live elsewhere are injected by the loader, not repeated here:
# hover altitude h (stack.yaml controller.reference.sequencer.hover_altitude), gyro full scale
# (stack.yaml marg.gyro_range); completion, success and settling are analysis.yaml `escape`.
policy_node:
  ros__parameters:
    policy:
      schema_version: 1
      action:
        # a in [-1, 1]^4 -> residual [du_z, d_delta_v, d_v_0, d_delta_sigma] (MODEL.md 9.2)
        residual_lower: [-5.0, -3.0, -3.5, -0.15]   # V, V, V, -; a = -1
        residual_upper: [8.0, 3.0, 3.5, 0.15]       # V, V, V, -; a = +1
        # affine: lo + (a + 1) (hi - lo) / 2, so a = 0 is +1.5 V on u_z (Flappy);
        # zero_centered: a hi for a > 0, -a lo for a < 0, so a = 0 is no residual (ours)
        scaling: affine
      observation:
        position_bound: 1.0           # m; |fused p - p_T| per axis is clipped here (Box bound)
        velocity_bound: 10.0          # m/s; |fused v| per axis (Box bound)
        # The policy sees each clipped value divided by its scale (1: raw SI values, Flappy)
        position_scale: 1.0           # m
        velocity_scale: 1.0           # m/s
        rate_scale: 1.0               # rad/s
      task:
        target_offset: [-0.21, 0.0, 0.0]   # m; p_T - p0, three wing lengths backward (paper)
        target_heading: 3.141592653589793  # rad; psi_T = 180 deg (paper)
        # jump: the reference is at rest at p_T from t0 (the paper's setpoint jump);
        # transit: supervisor.set_setpoint alone (sequencer transit speed, waypoint filter)
        setpoint: jump
        episode_length: 2.0           # s after the trigger; the paper's T
        # the residual is dropped for good once the completion condition (analysis.yaml
        # escape, flapping_flight.escape: the one home of issue 6's completion, success and
        # settle thresholds) is met on: true_state (Flappy's latch, MODEL.md 9.3) or estimate
        # (the fused state the onboard policy node has)
        latch: true_state
      hover:
        # Converged hover before the trigger, judged on the fused estimate (what the robot has):
        # HOVER mode and, for `window` s, within these of p0 and heading 0.
        ground_time: 0.5              # s on the floor before the takeoff (MARG alignment)
        window: 0.5                   # s
        position_tolerance: 0.05      # m; 3-D distance to p0
        speed_tolerance: 0.4          # m/s
        tilt_tolerance: 0.35          # rad (20 deg)
        heading_tolerance: 0.26       # rad (15 deg)
        timeout: 10.0                 # s after the takeoff; no converged hover by then: rejected
      reward:
        # MODEL.md 9.5 weights (the authors' get_reward), mirrored to the paper frame:
        # cost = cost_scale (action sum a^2 + action_rate sum (a - a_prev)^2 + position |p_T - p|
        #        + attitude |(roll, pitch, yaw - psi_T)| + velocity |v| + rate |omega_B|)
        # r = 1 / (cost^2 + epsilon) + heading (i_B . h_T) + upright min(0, R33)
        #     + translation min(0, translation_margin - s), s = distance still to go along x
        action: 2.0e-4                # 1 / action unit^2
        action_rate: 2.0              # 1 / action unit^2; a_prev is reset every episode (B5)
        position: 4.0e-3              # 1/m
        attitude: 8.0e-3              # 1/rad
        velocity: 5.0e-4              # s/m
        rate: 6.0e-4                  # s/rad
        cost_scale: 3.0               # -
        epsilon: 1.0e-6               # -
        heading: 4.0                  # -; i_B . (cos psi_T, sin psi_T, 0) = -R11 here
        upright: 1.0                  # -
        translation: 24.0             # 1/m; 6 * 4 * min(0, x + 0.05) in Flappy's frame
        translation_margin: 0.05      # m
      termination:
        # MODEL.md 9.6 mirrored to the paper frame (s = x - x_T along the escape), plus contact
        overshoot: 0.1                # m; s < -overshoot (Flappy x > 0.1)
        backward: 0.3                 # m; s > backward (Flappy x < -0.3)
        lateral: 0.2                  # m; |y - y_T| > lateral
        vertical: 0.2                 # m; |z - z_T| > vertical
        heading_deadline: 0.3         # s; after it, i_B . h_T < 0 ends the episode
        translation_deadline: 0.35    # s; after it, s > translation_remaining ends it
        translation_remaining: 0.08   # m
        deadlines: true               # apply the two deadline ends in training (MODEL.md 9.6)
        heuristics_in_evaluation: false   # evaluation runs judge success, not these shortcuts
      env:
        randomize: true               # dynamics randomization (MODEL.md 10) per vehicle
        sensor_noise: true
        # Converged hovers are cached per randomized vehicle and restored by deep copy:
        vehicles: 64                  # randomized vehicles in the training pool
        snapshots: 4                  # converged-hover states kept per vehicle ...
        snapshot_spacing: 0.25        # s ... this far apart in the same hover
    # policy_node's own settings (policy/nodes/policy_node.py); `policy` above is the spec and
    # task it shares with the training environment.
    # run id in policy/weights/ or a folder path; '' = the last run id in name order.
    # dagger-g75 (imitation: 97 % success, 19.6 wingbeats); td3-latch5-s5 (TD3: 92 %, 16.9)
    weights: dagger-g75
    # Weights trained on other parameter files (params hash): true loads them with a warning
    # (the observation/action spec must still match, always); false refuses them.
    allow_params_change: true
    node:
      schema_version: 1
      diagnostics_period: 1.0         # s sim; /diagnostics at 1 Hz (ARCHITECTURE.md section 3)
      # Safety abort while armed: estimated tilt beyond this (90 deg: upside down, the upright
      # reward's min(0, R33) edge; the escape tilts on purpose, the controller's 40 deg limit is
      # suspended in a maneuver)
      max_tilt: 1.5707963267948966    # rad
      # After completion or the episode timeout the residual is dropped (zeros) and the maneuver
      # is released once the estimated tilt is within policy.hover.tilt_tolerance (so the
      # controller's tilt limit cannot cut a still-tilted robot), at the latest after this:
      release_timeout: 1.0            # s sim
      # After arming, controller/state must show the reference at p_T (the jump) within this
      setpoint_timeout: 0.02          # s sim (10 ticks)
      # controller/state older than this against the odom stamp: mode unknown (no hover; abort)
      state_timeout: 0.02             # s sim (10 ticks of best-effort telemetry)
      odom_buffer: 50                 # odom messages kept for the arming reply (0.1 s)
      service_timeout: 2.0            # s wall; no maneuver reply by then: disarm and report

policy_training:
  ros__parameters:
    training:
      schema_version: 1
      # ddpg (the paper) or td3 (ours: twin critics, delayed actor, target policy smoothing)
      algorithm: ddpg
      td3_policy_delay: 2             # TD3 defaults (Fujimoto 2018)
      td3_target_noise: 0.2
      td3_noise_clip: 0.5
      seed: 0
      episodes: 500                   # training episodes (about, the paper)
      max_timesteps: 1000000          # hard cap on env steps
      epoch_steps: 10000              # samples per epoch (the paper; logs, checkpoints)
      reward_scale: 0.05              # the paper and Flappy
      # What the learner sees: scale r (paper) or scale symlog(r) = scale sign(r) log(1 + |r|)
      # (ours: the paper's 1 / (cost^2 + 1e-6) spans 1e2..1e6 per step)
      reward_transform: linear
      # Paper defaults ("as Lillicrap": gamma 0.99, tau 0.001, batch 64, replay 1e6, OU 0.2,
      # critic L2 1e-2). MODEL.md 9.7 (what the authors ran): gamma 1.0, tau 0.003, batch 256,
      # replay 1e7, OU sigma 0.5, no L2, critic 2x128, 5000 gradient steps per 10000 samples.
      actor_layers: [32, 32]          # tanh hidden, tanh output (paper)
      critic_layers: [64, 64]         # tanh hidden, linear output (Flappy; see MODEL.md 11.2)
      final_layer_init: 3.0e-3        # U(+-) of both output layers (Lillicrap, Flappy)
      gamma: 0.99
      tau: 0.001
      batch_size: 64
      buffer_size: 1000000
      actor_learning_rate: 1.0e-4
      critic_learning_rate: 1.0e-3
      critic_l2: 1.0e-2
      # Actor loss -Q(s, pi(s)) + actor_action_l2 sum pi(s)^2 (ours: keeps the residual small
      # where the critic knows nothing; 0 = the paper)
      actor_action_l2: 0.0
      # Paid once, in the learner's units, at the step the completion latches: this times
      # policy.task.Task.latch_quality (+1 with the heading already within the hold's 30 deg,
      # else -1; minus |x_dot| / 1 m/s). The paper's reward never sees the hold, and a
      # completion 30-45 deg off or at full speed fails it (ours; 0 = the paper)
      latch_reward: 0.0
      learning_starts: 1000           # samples before the first update, drawn by ...
      warmup: random                  # ... random: uniform actions (SB3, Lillicrap); policy:
                                      # the (near-zero) actor plus exploration noise (ours)
      train_every: 1                  # env steps between update rounds ...
      gradient_steps: 1               # ... and gradient steps per round
      ou_sigma: 0.2
      ou_theta: 0.15
      ou_dt: 0.01
      # A timeout is a terminal (Flappy, no bootstrapping) unless this is true.
      timeout_bootstrap: false
      eval_episodes: 5                # deterministic evaluation episodes (training curve) ...
      eval_every: 5                   # ... every this many epochs (and at the end)
      eval_seed: 1000                 # seed of their vehicles (never trained on)
      select: last                    # last: the final actor; best: best epoch evaluation
      # algorithm dagger (ours, policy/imitation.py): DAgger on a teacher that is a copy of the
      # flying ARC with faster lateral gains, its reference held short of p_T until the turn is
      # most of the way done. Each round flies every (vehicle, snapshot) of the pool once; then
      # the actor is fitted to all labels so far. Measured, session 9 (100 vehicles, seed
      # 2000): the teacher itself 98 % success at 19.1 wingbeats (gate 75 deg), 98 % at 18.7
      # (90 deg), 96 % at 17.9 (100 deg), 93 % at 16.7 (110 deg); ungated 70 %, 13.2 (30).
      imitation:
        teacher_pole: 6.5             # 1/s; jerk gains (3p, 3p^2, p^3) on x and y (ours: 5, 6)
        teacher_gate: 1.3089969389957472   # rad (75 deg) of heading error ...
        teacher_standoff: 0.06        # m ... above which the reference stands this short of p_T
        betas: [1.0, 0.5, 0.2, 0.0, 0.0]   # per round: P(act with the teacher), else the actor
        fit_epochs: 40                # passes over all labels after each round
        batch_size: 256
        learning_rate: 1.0e-3         # Adam

    evaluation:
      schema_version: 1
      weights: dagger-g75             # run id in policy/weights/ ('' = the last in name order)
      episodes: 100
      seed: 2000
      plot_episodes: 10               # trajectories drawn in the Figure 5 plot
      # flapping-flight oracle (policy/oracle.py, ours): how fast could any residual fly the
      # escape on one vehicle? A cross-entropy search over an open-loop plan of residuals,
      # constant per block, judged by the issue's success on that vehicle's own (seeded)
      # flight. What it found: README, "The escape policy".
      oracle:
        blocks: 14                    # 14 blocks of ...
        block_ticks: 15               # ... 15 ticks (30 ms, about one wingbeat): 0.42 s
        population: 64
        elites: 8
        iterations: 40
        init_std: 0.6                 # of a in [-1, 1]
        min_std: 0.05
        smoothing: 0.7
        seed: 0
