name: dual-arm12
description: >
  Twelve joints: two small 6-DOF arms on one torso (builtin:dual-arm12). Every joint moves at
  once, joint space, with one 0.6 s quintic point-to-point move between dwells, under gravity,
  viscous and Coulomb friction, torque-constant error and ripple, and a 0.5 kg payload on the
  left tool the controller does not know. The twelve ODrive axes are on six classic 1 Mbit/s
  drive buses, two a bus, and the servos on three control buses (on one bus each, the drive bus
  would carry 333 % and the control bus 265 %).
duration_s: 1.5
robot: {urdf: "builtin:dual-arm12", tool_frame: left_tool0}
control: {space: joint}
# Per arm: base_yaw, shoulder, elbow (gear 100, 20-30e-6 kg m^2 rotors: 0.2-0.3 kg m^2 reflected),
# wrist_roll, wrist_pitch, flange_roll (gear 100, 3-5e-6 kg m^2 rotors). J_n is the reflected
# rotor plus the link inertia seen by the joint at mid-motion; the DOB removes the rest.
joints:
  - {name: left_base_yaw, node_id: 0, drive_bus: drive, control_bus: control, J_n: 1.0, tau_max: 40.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.95, viscous: 1.5, coulomb: 2.0}}
  - {name: left_shoulder, node_id: 1, drive_bus: drive, control_bus: control, J_n: 1.1, tau_max: 60.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 1.05, ripple: 0.02}}
  - {name: left_elbow, node_id: 2, drive_bus: drive1, control_bus: control1, J_n: 0.35, tau_max: 30.0,
     plant: {rotor_inertia: 2.0e-5, kt_ratio: 0.97, viscous: 0.5, coulomb: 1.0}}
  - {name: left_wrist_roll, node_id: 3, drive_bus: drive1, control_bus: control1, J_n: 0.05, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 1.03, viscous: 0.1, coulomb: 0.3}}
  - {name: left_wrist_pitch, node_id: 4, drive_bus: drive2, control_bus: control1, J_n: 0.055, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 0.96, viscous: 0.1, coulomb: 0.3, ripple: 0.02}}
  - {name: left_flange_roll, node_id: 5, drive_bus: drive2, control_bus: control1, J_n: 0.03, K_tn: 1.5, tau_max: 6.0,
     plant: {rotor_inertia: 3.0e-6, kt_ratio: 1.02, viscous: 0.05, coulomb: 0.2}}
  - {name: right_base_yaw, node_id: 6, drive_bus: drive3, control_bus: control1, J_n: 1.0, tau_max: 40.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 1.04, viscous: 1.5, coulomb: 2.0}}
  - {name: right_shoulder, node_id: 7, drive_bus: drive3, control_bus: control2, J_n: 1.1, tau_max: 60.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.96, ripple: 0.02}}
  - {name: right_elbow, node_id: 8, drive_bus: drive4, control_bus: control2, J_n: 0.35, tau_max: 30.0,
     plant: {rotor_inertia: 2.0e-5, kt_ratio: 1.03, viscous: 0.5, coulomb: 1.0}}
  - {name: right_wrist_roll, node_id: 9, drive_bus: drive4, control_bus: control2, J_n: 0.05, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 0.98, viscous: 0.1, coulomb: 0.3}}
  - {name: right_wrist_pitch, node_id: 10, drive_bus: drive5, control_bus: control2, J_n: 0.055, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 1.04, viscous: 0.1, coulomb: 0.3, ripple: 0.02}}
  - {name: right_flange_roll, node_id: 11, drive_bus: drive5, control_bus: control2, J_n: 0.03, K_tn: 1.5, tau_max: 6.0,
     plant: {rotor_inertia: 3.0e-6, kt_ratio: 0.97, viscous: 0.05, coulomb: 0.2}}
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
    # left: base_yaw, shoulder, elbow, wrist_roll, wrist_pitch, flange_roll; then right (mirrored)
    - [0.0, -0.3, 0.6, 0.0, 0.3, 0.0,    0.0, -0.3, 0.6, 0.0, 0.3, 0.0]
    - [0.6, -0.8, 1.2, 0.9, -0.5, 1.2,  -0.6, -0.7, 1.1, -0.9, -0.4, -1.2]
  move_s: 0.6
  dwell_s: 0.2
emulator:
  payload: {mass: 0.5, com: [0.0, 0.0, 0.0]}
limits:
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "frames.corrupt", op: "==", value: 0}
