extends: paper-fig15
name: fault-encoder-stuck
description: >
  Fig. 15 with the elbow's encoder estimate stuck for 50 ms mid-move: the servo acts on a
  frozen position and velocity, the deviation grows while it lasts, and the DOB loop pulls
  the joint back once the encoder moves again.
faults:
  - {kind: encoder_stuck, joint: 2, at_cycle: 1200, duration_s: 0.05}
limits:
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.elbow.max", op: "<=", value: 0.2}
  - {key: "frames.corrupt", op: "==", value: 0}
