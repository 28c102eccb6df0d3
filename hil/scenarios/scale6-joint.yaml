name: scale6-joint
description: >
  Six joints, joint space: a UR5-class arm (builtin:arm6, 17 kg moving) moves all six joints
  at once from a working pose to another, one 1.2 s quintic point-to-point move between
  dwells (up to 1.4 rad/s and 3.6 rad/s^2), under gravity, harmonic-drive viscous and Coulomb
  friction, torque-constant error and ripple, and a 2 kg payload the controller does not know.
duration_s: 2.5
robot: {urdf: "builtin:arm6", tool_frame: tool0}
control: {space: joint}
# Drives: harmonic drives of 101:1 (base, wrists), 160:1 (shoulder) and 121:1 (elbow); rotor
# plus wave-generator inertias 4e-5 (base, shoulder), 3e-5 (elbow), 1e-5 (wrists) kg m^2, so
# 0.41 / 1.02 / 0.44 / 0.10 kg m^2 reflected; tau_max UR5's rated 150 / 150 / 150 / 28 / 28 /
# 28 N m; friction and torque-constant errors like arm3's, scaled to the larger joints.
# J_n is each joint's inertia at the start pose (trajectory.points[0]), rotor included: the
# diagonal of Pinocchio's joint-space inertia matrix (CRBA) of builtin:arm6, no payload, plus
# the reflected rotor inertia,
#   J_n[j] = pin.crba(model, model.createData(), q_start)[j, j] + rotor_inertia[j] * gear_ratio[j]**2
# (model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))), rounded to 3 digits. The
# configuration dependence, the payload and the rest are the DOB's to remove.
joints:
  - {name: base, node_id: 0, drive_bus: drive, control_bus: control, gear_ratio: 101, J_n: 0.955, K_tn: 13.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 0.96, viscous: 2.5, coulomb: 4.0}}
  - {name: shoulder, node_id: 1, drive_bus: drive, control_bus: control, gear_ratio: 160, J_n: 2.727, K_tn: 16.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 1.05, viscous: 3.0, coulomb: 5.0, ripple: 0.02}}
  - {name: elbow, node_id: 2, drive_bus: drive1, control_bus: control, gear_ratio: 121, J_n: 1.149, K_tn: 12.0, tau_max: 150.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.97, viscous: 2.0, coulomb: 3.5}}
  - {name: wrist1, node_id: 3, drive_bus: drive1, control_bus: control1, gear_ratio: 101, J_n: 0.121, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 1.03, viscous: 0.4, coulomb: 0.8}}
  - {name: wrist2, node_id: 4, drive_bus: drive2, control_bus: control1, gear_ratio: 101, J_n: 0.106, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 0.96, viscous: 0.4, coulomb: 0.8, ripple: 0.02}}
  - {name: wrist3, node_id: 5, drive_bus: drive2, control_bus: control1, gear_ratio: 101, J_n: 0.102, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 1.02, viscous: 0.3, coulomb: 0.6}}
# Bus plan: two drives a 1 Mbit/s classic bus (drive, drive1, drive2: 57 % worst case each),
# three servos a control bus (control with the monitoring frames, control1); see README.
buses:
  drive2: {channel: vcan3, udp_port: 43123}
  control1: {channel: vcan10, udp_port: 43130, data_bitrate: 5000000}
trajectory:
  kind: joint_ptp
  points:
    # base, shoulder, elbow, wrist1, wrist2, wrist3 (rad); the first is the start
    - [0.0, -1.9, 1.9, -1.57, -1.57, 0.0]
    - [0.8, -1.3, 1.2, -1.0, -0.9, 0.9]
  move_s: 1.2
  dwell_s: 0.5
emulator:
  payload: {mass: 2.0, com: [0.0, 0.0, 0.05]}
limits:
  # achieved, lockstep, seeds 0-3: joint max 0.40-0.42 mrad, final <= 11 urad (1-3 encoder
  # counts); tool 0.25 mm max
  - {key: "deviation.joint.*.max", op: "<=", value: 8.0e-4}
  - {key: "deviation.joint.*.final", op: "<=", value: 3.0e-5}
  - {key: "deviation.task.pos_max_m", op: "<=", value: 5.0e-4}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "frames.corrupt", op: "==", value: 0}
