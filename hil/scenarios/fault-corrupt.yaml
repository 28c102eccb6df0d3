extends: paper-fig15
name: fault-corrupt
description: >
  Fig. 15 with three AccRefs to the shoulder corrupted on the wire mid-move: each is counted
  and never applied (the servo runs that cycle on its previous AccRef), and the arm tracks
  as in Fig. 15.
faults:
  - {kind: corrupt, message: AccRef_J1, count: 3, at_cycle: 1200}
limits:
  - {key: "frames.per_message.AccRef_J1.corrupt", op: "==", value: 3}
  - {key: "frames.corrupt", op: "==", value: 3}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.*.max", op: "<=", value: 1.0e-3}
  - {key: "servo.shoulder.acc_ref_stale", op: "==", value: 3}
  - {key: "servo.*.holding", op: "==", value: 0}
