"""A bench composed of nodes: the run planned (`run.plan`: engine, robot, buses and their
worst-case timing checked, the spec built) and run (`run.run_bench`) on one of two engines,
the processes engine (`supervisor`, forking each node with `spawn` from the role registry
`roles`) or the in-process engine (`inproc`, with the wire model `wire`); how each stop
ends (`stops`). The node framework the roles are built on is `hil.runtime`, which imports no
role and nothing of this package."""
