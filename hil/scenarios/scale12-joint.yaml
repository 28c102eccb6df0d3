name: scale12-joint
description: >
  Twelve joints, joint space: two UR5-class arms on one torso (builtin:dual-arm6-12) move all
  twelve joints at once, one 1.2 s quintic point-to-point move each between dwells, under
  gravity, harmonic-drive viscous and Coulomb friction, torque-constant error and ripple, and
  a 2 kg payload on the left tool the controller does not know.
duration_s: 2.5
robot: {urdf: "builtin:dual-arm6-12", tool_frame: left_tool0}
control: {space: joint}
# Each arm: the drives of scale6-joint (harmonic drives 101:1, 160:1, 121:1, 101:1 x 3; rotor
# plus wave-generator inertias 4e-5 / 4e-5 / 3e-5 / 1e-5 x 3 kg m^2; tau_max 150 / 150 / 150
# / 28 / 28 / 28 N m), the right arm with other torque-constant errors.
# J_n is each joint's inertia at the start pose (trajectory.points[0]), rotor included: the
# diagonal of Pinocchio's joint-space inertia matrix (CRBA) of builtin:dual-arm6-12, no
# payload, plus the reflected rotor inertia,
#   J_n[j] = pin.crba(model, model.createData(), q_start)[j, j] + rotor_inertia[j] * gear_ratio[j]**2
# (model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))), rounded to 3 digits. The
# torso is fixed, so each arm's block is arm6's at the same joint angles.
joints:
  - {name: left_base, node_id: 0, drive_bus: drive, control_bus: control, gear_ratio: 101, J_n: 0.955, K_tn: 13.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 0.96, viscous: 2.5, coulomb: 4.0}}
  - {name: left_shoulder, node_id: 1, drive_bus: drive, control_bus: control, gear_ratio: 160, J_n: 2.727, K_tn: 16.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 1.05, viscous: 3.0, coulomb: 5.0, ripple: 0.02}}
  - {name: left_elbow, node_id: 2, drive_bus: drive1, control_bus: control1, gear_ratio: 121, J_n: 1.149, K_tn: 12.0, tau_max: 150.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.97, viscous: 2.0, coulomb: 3.5}}
  - {name: left_wrist1, node_id: 3, drive_bus: drive1, control_bus: control1, gear_ratio: 101, J_n: 0.121, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 1.03, viscous: 0.4, coulomb: 0.8}}
  - {name: left_wrist2, node_id: 4, drive_bus: drive2, control_bus: control1, gear_ratio: 101, J_n: 0.106, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 0.96, viscous: 0.4, coulomb: 0.8, ripple: 0.02}}
  - {name: left_wrist3, node_id: 5, drive_bus: drive2, control_bus: control1, gear_ratio: 101, J_n: 0.102, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 1.02, viscous: 0.3, coulomb: 0.6}}
  - {name: right_base, node_id: 6, drive_bus: drive3, control_bus: control1, gear_ratio: 101, J_n: 0.955, K_tn: 13.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 1.04, viscous: 2.5, coulomb: 4.0}}
  - {name: right_shoulder, node_id: 7, drive_bus: drive3, control_bus: control2, gear_ratio: 160, J_n: 2.727, K_tn: 16.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 0.95, viscous: 3.0, coulomb: 5.0, ripple: 0.02}}
  - {name: right_elbow, node_id: 8, drive_bus: drive4, control_bus: control2, gear_ratio: 121, J_n: 1.149, K_tn: 12.0, tau_max: 150.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 1.03, viscous: 2.0, coulomb: 3.5}}
  - {name: right_wrist1, node_id: 9, drive_bus: drive4, control_bus: control2, gear_ratio: 101, J_n: 0.121, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 0.97, viscous: 0.4, coulomb: 0.8}}
  - {name: right_wrist2, node_id: 10, drive_bus: drive5, control_bus: control2, gear_ratio: 101, J_n: 0.106, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 1.04, viscous: 0.4, coulomb: 0.8, ripple: 0.02}}
  - {name: right_wrist3, node_id: 11, drive_bus: drive5, control_bus: control2, gear_ratio: 101, J_n: 0.102, K_tn: 3.0, tau_max: 28.0,
     plant: {rotor_inertia: 1.0e-5, kt_ratio: 0.98, viscous: 0.3, coulomb: 0.6}}
# Bus plan: two drives a 1 Mbit/s classic bus (drive .. drive5: 57 % worst case each); the
# control side on three FD buses: control (two servos and the monitoring frames, which cost as
# much as three more), control1 and control2 (five servos each); see README.
buses:
  drive2: {channel: vcan3, udp_port: 43123}
  drive3: {channel: vcan4, udp_port: 43124}
  drive4: {channel: vcan5, udp_port: 43125}
  drive5: {channel: vcan6, udp_port: 43126}
  control1: {channel: vcan10, udp_port: 43130, data_bitrate: 5000000}
  control2: {channel: vcan11, udp_port: 43131, data_bitrate: 5000000}
trajectory:
  kind: joint_ptp
  points:
    # left: base, shoulder, elbow, wrist1, wrist2, wrist3; then right (rad); the first is the start
    - [0.0, -1.9, 1.9, -1.57, -1.57, 0.0,   0.0, -1.9, 1.9, -1.57, -1.57, 0.0]
    - [0.8, -1.3, 1.2, -1.0, -0.9, 0.9,    -0.8, -1.4, 1.3, -1.1, -2.2, -0.9]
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
