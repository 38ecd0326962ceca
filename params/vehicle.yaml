# The 12 g two-motor flapping-wing robot ("flapper_sc_nominal"), the single source of every
# physical number of the plant. SI units. Source: MODEL.md sections 1, 2 and 4 (the authors'
# URDF flapper_sc_nominal.urdf and mav_config_list.json entry 0, restated there).
# Link frames: torso = body B (x ventral, y left, z up); inertia tensors about each link's CoM,
# axes parallel to the link frame, in the order [ixx, iyy, izz, ixy, ixz, iyz].
/**:
  ros__parameters:
    vehicle:
      schema_version: 1
      name: flapper_sc_nominal
      torso:
        mass: 10.9067e-3                                     # kg
        com: [0.1797e-3, 0.0008e-3, -1.3998e-3]              # m, in B
        inertia: [4238.1285e-9, 3970.1646e-9, 2440.9505e-9, -76.8896e-9, 16.5500e-9, 0.3011e-9]  # kg m^2
      leading_edge_left:
        mass: 0.7081e-3
        com: [-0.2837e-3, 3.3023e-3, -6.3984e-3]
        inertia: [132.8411e-9, 47.7258e-9, 90.6904e-9, -0.0416e-9, -0.4990e-9, 12.5149e-9]
      leading_edge_right:
        mass: 0.7081e-3
        com: [-0.2837e-3, -3.3023e-3, -6.3984e-3]
        inertia: [132.8411e-9, 47.7258e-9, 90.6904e-9, 0.0416e-9, -0.4990e-9, -12.5149e-9]
      wing_left:
        mass: 0.0626e-3
        com: [0.0024e-3, 37.3242e-3, -9.8917e-3]
        inertia: [21.4402e-9, 2.2204e-9, 19.2209e-9, -0.0000e-9, -0.0001e-9, 0.1968e-9]
      wing_right:
        mass: 0.0626e-3
        com: [-0.0024e-3, -37.3242e-3, -9.8917e-3]
        inertia: [21.4402e-9, 2.2204e-9, 19.2209e-9, -0.0000e-9, 0.0001e-9, -0.1968e-9]
      hinge:
        shoulder_width: 13.95e-3          # m, |y| of each stroke hinge in B (d0)
        stroke_plane_offset: 18.9913e-3   # m, z of the stroke hinges in B (ds)
      stroke:
        lower: -1.63                      # rad, both sides (hard stop)
        upper: 1.63                       # rad
        stiffness_left: 0.013384289       # N m/rad, torsional spring
        stiffness_right: 0.013384289      # N m/rad
        mid_left: 0.0                     # rad, spring rest position
        mid_right: 0.0                    # rad
        damping: 8.0e-9                   # N m s/rad
        friction: 1.0e-9                  # N m, Coulomb
      rotate:
        lower_left: -0.7854               # rad, passive wing-rotation stop (hard)
        upper_left: 0.7854                # rad
        lower_right: -0.7854              # rad
        upper_right: 0.7854               # rad
        damping: 1.0e-9                   # N m s/rad
        friction: 1.0e-8                  # N m, Coulomb
      motor:
        resistance_left: 12.4             # ohm, armature
        resistance_right: 12.4            # ohm
        torque_constant: 1.75e-3          # N m/A (also the back-EMF constant, V s/rad)
        gear_ratio: 10.0                  # motor turns per stroke turn
        efficiency: 0.9                   # multiplies every output-torque term (MODEL.md 2)
        friction: 2.0e-5                  # N m, Coulomb, at the motor shaft
        damping: 9.74e-9                  # N m s/rad, at the motor shaft
        rotor_inertia: 7.03e-10           # kg m^2; reflected as stroke armature N^2 eta J_m
      drive:
        frequency: 34.0                   # Hz, wingbeat
        voltage_limit: 18.0               # V, each motor's waveform is clipped to +-this
      aero:
        air_density: 1.18009482370369     # kg/m^3
        wing_length: 0.07                 # m, R
        mean_chord: 0.021212121212121     # m, c_bar
        r00: 0.999407407407407            # non-dimensional chord moments (MODEL.md 4.5)
        r11: 0.450820740740741
        r22: 0.284203623407408
        r33: 0.205833311654341
        z_cp0: 1.028078968449933          # non-dimensional chord-squared moments
        z_cp1: 0.415846717980795
        z_cp2: 0.246352600140835
        z_rd: 1.174547978303502           # fourth chord moment
        rotational_damping: 5.0           # C_rd
        # C_N(a) = cn[0] sin(2a) cos(a) + cn[1] sin(a) + cn[2] cos(2a) sin(a)
        normal_coefficients: [1.8, 1.95, -1.5]
        # d_cp(a) = cp[0] + cp[1] cos(a) + cp[2] cos(3a) + cp[3] cos(5a), fraction of chord
        cop_coefficients: [0.46, -0.332, -0.037, -0.013]
      geometry:                           # collision and visual shapes, link frames (m)
        torso_box_half: [2.25e-3, 16.2e-3]          # x, y half extents of the central box
        torso_box_z: [-11.9e-3, 22.9e-3]            # z extent of the central box
        base_half: 65.0e-3                          # half side of the square base plate
        base_z: -15.0e-3                            # z of the base plate
        base_thickness: 1.0e-3                      # plate thickness
        wing_span: [6.5e-3, 70.0e-3]                # |y| extent of the membrane from the hinge
        wing_chord_z: [-24.94e-3, 0.0]              # z extent of the membrane
        wing_thickness: 0.5e-3                      # membrane half thickness for collision
