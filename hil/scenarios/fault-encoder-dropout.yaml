extends: paper-fig15
name: fault-encoder-dropout
description: >
  Fig. 15 with the elbow's encoder estimates gone from the bus mid-move. The cycle goes on
  without the elbow (its drive keeps the last setpoint); in lockstep a missing input is a
  timeout and a fault, and the elbow's servo names the lost estimate at half the lockstep
  timeout, before the controller would time out on its JointState. The bench Estops the
  elbow's axis and makes a controlled stop of the others; the limits bound when each is safe.
  They judge a --lockstep run; in realtime the servo's loss is a fault after
  servo.encoder_timeout_s.
runtime: {lockstep_timeout_s: 0.6}
faults:
  - {kind: encoder_dropout, joint: 2, at_cycle: 1200, duration_s: 1.0}
limits:
  - {key: "faults.category", op: "==", value: 1}
  - {key: "faults.detect_ms", op: "<=", value: 600}
  - {key: "faults.safe_ms.elbow", op: "<=", value: 700}
  - {key: "faults.safe_ms.*", op: "<=", value: 900}
  - {key: "deviation.joint.*.max", op: "<=", value: 0.2}
  - {key: "frames.corrupt", op: "==", value: 0}
