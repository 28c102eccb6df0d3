extends: paper-fig15
name: fault-delay
description: >
  Fig. 15 with two AccRefs to the shoulder held back two cycles mid-move: each comes too
  late for its cycle, which runs on the previous AccRef (stale), and, older than the AccRef
  the servo holds by then, is never applied; the counters show them out of order, and the arm tracks as in Fig. 15.
faults:
  - {kind: delay, message: AccRef_J1, count: 2, delay_cycles: 2, at_cycle: 1200}
limits:
  - {key: "frames.per_message.AccRef_J1.out_of_order", op: ">=", value: 1}
  - {key: "frames.corrupt", op: "==", value: 0}
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.*.max", op: "<=", value: 1.0e-3}
  - {key: "servo.shoulder.acc_ref_stale", op: "==", value: 2}
  - {key: "servo.*.holding", op: "==", value: 0}
