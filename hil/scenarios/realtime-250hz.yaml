extends: paper-fig15
name: realtime-250hz
description: >
  Fig. 15 at 250 Hz (T = 4 ms): realtime with four times the room a cycle, for a machine
  that does not hold the paper's 1 kHz (on a slow day of the project's 2-core VM, 1 kHz
  skipped most periods and this held, its figures those of the lockstep run:
  benchmarks/README.md). --lockstep and --engine inproc give the 1 kHz figures on any machine.
period_s: 0.004
emulator:
  substeps: 8  # integration at 500 us: the figures of 16 substeps (benchmarks/README.md)
  pll_substeps: 16  # the drive's 2000 rad/s encoder PLL stays stable at 250 us a step
