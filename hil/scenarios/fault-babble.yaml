extends: paper-fig15
name: fault-babble
description: >
  Fig. 15 with a babbling node: the emulator floods the control bus with the
  highest-priority ID for 0.2 s. The log shows the overload (bus load above 100 % in 10 ms
  windows) and every node filters the ID out. On a real CAN bus arbitration would starve
  the other frames; the bench's virtual buses do not arbitrate, so the loop goes on. The
  wire model (--engine inproc --wire) arbitrates: the babbler's own transmit queue
  (buses.control.txqueuelen, 10) refuses most of its frames, the others' frames come late
  or are refused, and `hil up` and `hil inspect` count them.
faults:
  - {kind: babble, node: emulator, at_cycle: 1000, duration_s: 0.2, frames_per_cycle: 40}
limits:
  - {key: "buses.control.peak_load_pct", op: ">=", value: 100}
  - {key: "frames.lost", op: "==", value: 0}
  - {key: "frames.corrupt", op: "==", value: 0}
  - {key: "deviation.joint.*.final", op: "<=", value: 1.0e-4}
  - {key: "servo.*.acc_ref_stale", op: "==", value: 0}
