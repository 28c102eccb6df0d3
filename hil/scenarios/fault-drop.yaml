extends: paper-fig15
name: fault-drop
description: >
  Fig. 15 with a burst of three AccRefs to the shoulder lost on the wire mid-move: the
  counters show the three lost, the servo runs those cycles on its previous AccRef (counted
  stale, in lockstep after runtime.loss_timeout_s), and the arm tracks as in Fig. 15.
faults:
  - {kind: drop, message: AccRef_J1, count: 3, at_cycle: 1200}
limits:
  - {key: "frames.per_message.AccRef_J1.lost", op: "==", value: 3}
  - {key: "frames.lost", op: "==", value: 3}
  - {key: "frames.corrupt", op: "==", value: 0}
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.*.max", op: "<=", value: 1.0e-3}
  - {key: "servo.shoulder.acc_ref_stale", op: "==", value: 3}
  - {key: "servo.*.holding", op: "==", value: 0}
