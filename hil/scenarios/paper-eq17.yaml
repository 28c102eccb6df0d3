name: paper-eq17
description: >
  The disturbance sensitivity of eq. (17). The arm holds a pose while multisine torques
  act on every joint: 13 lines a joint from about 1.6 to 300 rad/s, whole periods of the
  12 s window (multiples of 2 pi / 12 s), interleaved so that no two joints share a line;
  9 N m on the three lowest (where the DOB rejects most), 2 N m on the rest. hil inspect
  reports per joint and line the gain from the true tau_dis (SimTruth) to q_cmd - q
  (sensitivity.<joint>), against the sampled loop's theory and eq. (17) as printed. J_n is
  each joint's inertia at this pose (M_jj with the rotor, over kt_ratio): eq. (17) treats
  tau_dis as a disturbance from outside, and with an inertia error part of tau_dis is the
  held current itself, which the sampled loop takes differently (up to 0.9 dB at the
  lowest lines with the default J_n).
duration_s: 12.5
control: {space: joint}
joints:
  - {name: base_yaw, node_id: 0, J_n: 1.317, tau_max: 60.0, plant: {kt_ratio: 0.95, viscous: 2.0, coulomb: 3.0}}
  - {name: shoulder, node_id: 1, J_n: 1.199, tau_max: 80.0, plant: {kt_ratio: 1.05, ripple: 0.02}}
  - {name: elbow, node_id: 2, drive_bus: drive1, J_n: 0.600, tau_max: 40.0, plant: {kt_ratio: 0.97}}  # two drives a bus
trajectory:
  kind: joint_ptp
  points:
    - [0.3, -0.3, 0.8]
  dwell_s: 0.5
emulator:
  disturbances:
    - {joint: 0, kind: multisine, amplitude: 9, w_rad_s: [1.570796, 3.141593, 4.712389]}
    - {joint: 0, kind: multisine, amplitude: 2, w_rad_s: [7.853982, 12.566371, 20.420352, 31.415927, 50.265482, 80.110613, 100.530965, 130.376095, 199.491134, 300.022098]}
    - {joint: 1, kind: multisine, amplitude: 9, w_rad_s: [2.094395, 3.665191, 5.235988]}
    - {joint: 1, kind: multisine, amplitude: 2, w_rad_s: [8.377580, 13.089969, 20.943951, 31.939525, 50.789081, 80.634211, 101.054564, 130.899694, 200.014732, 300.545697]}
    - {joint: 2, kind: multisine, amplitude: 9, w_rad_s: [2.617994, 4.188790, 5.759587]}
    - {joint: 2, kind: multisine, amplitude: 2, w_rad_s: [8.901179, 13.613568, 21.467550, 32.463124, 51.312680, 81.157810, 101.578162, 131.423293, 200.538331, 301.069296]}
limits:
  - {key: "sensitivity_fit.*.max_error_db_to_100", op: "<=", value: 1.0}
  - {key: "sensitivity_fit.*.max_error_db_above_100", op: "<=", value: 3.0}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "frames.corrupt", op: "==", value: 0}
