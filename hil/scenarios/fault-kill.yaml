extends: paper-fig15
name: fault-kill
description: >
  Fig. 15 with the shoulder's servo killed (SIGKILL) a second in: the supervisor sees it
  die at once and Estops its axis (the drive's watchdog would disarm it too), the other
  servos hold on their own DOB loops, then set their axes IDLE; the log says when.
faults:
  - {kind: kill, node: servo1, at_s: 1.0}
limits:
  - {key: "faults.safe_ms.shoulder", op: "<=", value: 102}
  - {key: "faults.safe_ms.*", op: "<=", value: 500}
  - {key: "faults.category", op: "==", value: 1}
