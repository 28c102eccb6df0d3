name: dual-arm12
description: >
  Twelve joints: two small 6-DOF arms on one torso (builtin:dual-arm12). Every joint moves at
  once, joint space, with one 0.6 s quintic point-to-point move between dwells, under gravity,
  viscous and Coulomb friction, torque-constant error and ripple, and a 0.5 kg payload on the
  left tool the controller does not know. One classic drive bus at 1 Mbit/s carries all twelve
  ODrive axes, which is more than it can: the run reports a drive-bus load above 100 %.
duration_s: 1.5
robot: {urdf: "builtin:dual-arm12", tool_frame: left_tool0}
control: {space: joint}
# Per arm: base_yaw, shoulder, elbow (gear 100, 20-30e-6 kg m^2 rotors: 0.2-0.3 kg m^2 reflected),
# wrist_roll, wrist_pitch, flange_roll (gear 100, 3-5e-6 kg m^2 rotors). J_n is the reflected
# rotor plus the link inertia seen by the joint at mid-motion; the DOB removes the rest.
joints:
  - {name: left_base_yaw, node_id: 0, J_n: 1.0, tau_max: 40.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.95, viscous: 1.5, coulomb: 2.0}}
  - {name: left_shoulder, node_id: 1, J_n: 1.1, tau_max: 60.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 1.05, ripple: 0.02}}
  - {name: left_elbow, node_id: 2, J_n: 0.35, tau_max: 30.0,
     plant: {rotor_inertia: 2.0e-5, kt_ratio: 0.97, viscous: 0.5, coulomb: 1.0}}
  - {name: left_wrist_roll, node_id: 3, J_n: 0.05, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 1.03, viscous: 0.1, coulomb: 0.3}}
  - {name: left_wrist_pitch, node_id: 4, J_n: 0.055, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 0.96, viscous: 0.1, coulomb: 0.3, ripple: 0.02}}
  - {name: left_flange_roll, node_id: 5, J_n: 0.03, K_tn: 1.5, tau_max: 6.0,
     plant: {rotor_inertia: 3.0e-6, kt_ratio: 1.02, viscous: 0.05, coulomb: 0.2}}
  - {name: right_base_yaw, node_id: 6, J_n: 1.0, tau_max: 40.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 1.04, viscous: 1.5, coulomb: 2.0}}
  - {name: right_shoulder, node_id: 7, J_n: 1.1, tau_max: 60.0,
     plant: {rotor_inertia: 3.0e-5, kt_ratio: 0.96, ripple: 0.02}}
  - {name: right_elbow, node_id: 8, J_n: 0.35, tau_max: 30.0,
     plant: {rotor_inertia: 2.0e-5, kt_ratio: 1.03, viscous: 0.5, coulomb: 1.0}}
  - {name: right_wrist_roll, node_id: 9, J_n: 0.05, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 0.98, viscous: 0.1, coulomb: 0.3}}
  - {name: right_wrist_pitch, node_id: 10, J_n: 0.055, K_tn: 2.0, tau_max: 10.0,
     plant: {rotor_inertia: 5.0e-6, kt_ratio: 1.04, viscous: 0.1, coulomb: 0.3, ripple: 0.02}}
  - {name: right_flange_roll, node_id: 11, J_n: 0.03, K_tn: 1.5, tau_max: 6.0,
     plant: {rotor_inertia: 3.0e-6, kt_ratio: 0.97, viscous: 0.05, coulomb: 0.2}}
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
