extends: paper-fig15
name: fault-drive-error
description: >
  Fig. 15 with the shoulder's drive reporting an error mid-move: the drive disarms (its
  brake holds the joint), its servo sends it no torque from then on, and the other joints
  keep tracking.
faults:
  - {kind: drive_error, joint: 1, error: 1, at_cycle: 1200}
limits:
  - {key: "faults.drive_error.shoulder.torque_frames_after", op: "==", value: 0}
  - {key: "faults.drive_error.shoulder.idle_ms", op: "<=", value: 2}
  - {key: "deviation.joint.base_yaw.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.elbow.final", op: "<=", value: 1.0e-4}
  - {key: "frames.corrupt", op: "==", value: 0}
