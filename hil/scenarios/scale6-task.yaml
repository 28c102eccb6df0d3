name: scale6-task
description: >
  Six joints, task space (eq. 20-21): the UR5-class arm (builtin:arm6) moves its tool along a
  3-D path, a 0.25 m line down and across (peak 0.58 m/s), a 0.08 m circle in a tilted plane
  and the line back, under the disturbances of scale6-joint (gravity, harmonic-drive friction,
  torque-constant error, ripple, an unknown 2 kg payload). The 3 x 6 J_aco leaves three joints'
  motion to the null space (wrist3 all of it: tool0 is on its axis): the posture task
  (control.null_K1, null_K2) damps it and pulls it back to the start posture.
duration_s: 4.0
robot: {urdf: "builtin:arm6", tool_frame: tool0}
control: {space: task}
# Drives: harmonic drives of 101:1 (base, wrists), 160:1 (shoulder) and 121:1 (elbow); rotor
# plus wave-generator inertias 4e-5 (base, shoulder), 3e-5 (elbow), 1e-5 (wrists) kg m^2, so
# 0.41 / 1.02 / 0.44 / 0.10 kg m^2 reflected; tau_max UR5's rated 150 / 150 / 150 / 28 / 28 /
# 28 N m; friction and torque-constant errors like arm3's, scaled to the larger joints.
# J_n is each joint's inertia at the start pose (trajectory.start_q), rotor included: the
# diagonal of Pinocchio's joint-space inertia matrix (CRBA) of builtin:arm6, no payload, plus
# the reflected rotor inertia,
#   J_n[j] = pin.crba(model, model.createData(), q_start)[j, j] + rotor_inertia[j] * gear_ratio[j]**2
# (model = pin.buildModelFromUrdf(str(config.urdf_path(cfg)))), rounded to 3 digits. The
# configuration dependence, the payload and the rest are the DOB's to remove.
joints:
  - {name: base, node_id: 0, drive_bus: drive, control_bus: control, gear_ratio: 101, J_n: 1.546, K_tn: 13.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 0.96, viscous: 2.5, coulomb: 4.0}}
  - {name: shoulder, node_id: 1, drive_bus: drive, control_bus: control, gear_ratio: 160, J_n: 3.195, K_tn: 16.0, tau_max: 150.0,
     plant: {rotor_inertia: 4.0e-5, kt_ratio: 1.05, viscous: 3.0, coulomb: 5.0, ripple: 0.02}}
  - {name: elbow, node_id: 2, drive_bus: drive1, control_bus: control, gear_ratio: 121, J_n: 1.152, K_tn: 12.0, tau_max: 150.0,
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
  kind: task_path
  start_q: [0.3, -1.4, 1.6, -1.8, -1.57, 0.3]  # tool at (-0.4967, -0.2680, 0.3505) m
  dwell_s: 0.3
  segments:
    - {type: line, to: [-0.4467, -0.0480, 0.2505], duration_s: 0.8}
    - {type: circle, center: [-0.4467, -0.1280, 0.2505], axis: [0.4, 0.0, 1.0], angle_rad: 6.283185307179586, duration_s: 1.6}
    - {type: line, to: [-0.4967, -0.2680, 0.3505], duration_s: 0.8}
emulator:
  payload: {mass: 2.0, com: [0.0, 0.0, 0.05]}
limits:
  # achieved, lockstep, seeds 0-3: tool 0.32-0.33 mm max, <= 4 um final, 0.026 m/s velocity max
  - {key: "deviation.task.pos_max_m", op: "<=", value: 6.0e-4}
  - {key: "deviation.task.pos_final_m", op: "<=", value: 2.0e-5}
  - {key: "deviation.task.vel_max_mps", op: "<=", value: 0.05}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "frames.corrupt", op: "==", value: 0}
