extends: paper-fig15
name: fault-bus-off
description: >
  Fig. 15 with the controller falling off the control bus mid-move for 1.2 s of its clock
  (bus-off: it neither sends nor hears). The servos count the missing AccRefs lost and ride
  those cycles through on their previous ones (stale, in lockstep after
  runtime.loss_timeout_s); back on the bus, the controller takes up the servos' cycle, the
  cycles it never heard counted, and the arm tracks as in Fig. 15. The limits judge a
  --lockstep run; in realtime the servos hold after servo.stale_cycles, and the controller,
  deaf for longer than its 0.5 s stall timeout, faults and the bench stops.
faults:
  - {kind: bus_off, node: controller, at_cycle: 1200, duration_s: 1.2}
limits:
  - {key: "frames.corrupt", op: "==", value: 0}
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "deviation.joint.*.max", op: "<=", value: 1.0e-3}
  - {key: "frames.per_message.AccRef_J0.lost", op: ">=", value: 1}
  - {key: "frames.per_message.AccRef_J0.lost", op: "<=", value: 4}
  - {key: "frames.per_message.AccRef_J1.lost", op: ">=", value: 1}
  - {key: "frames.per_message.AccRef_J1.lost", op: "<=", value: 4}
  - {key: "frames.per_message.AccRef_J2.lost", op: ">=", value: 1}
  - {key: "frames.per_message.AccRef_J2.lost", op: "<=", value: 4}
  - {key: "servo.*.acc_ref_stale", op: ">=", value: 1}
  - {key: "servo.*.acc_ref_stale", op: "<=", value: 4}
  - {key: "servo.*.holding", op: "==", value: 0}
