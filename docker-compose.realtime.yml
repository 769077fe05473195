# Real-time priority for every process (docs/concepts/processes.md, "Real-time priority"), opted into with
# this file on top of docker-compose.yml (and docker-compose.secure.yml, if used):
#   docker compose -f docker-compose.yml -f docker-compose.realtime.yml up
#   HIL_REALTIME_PRIORITY=70 docker compose -f docker-compose.yml -f docker-compose.realtime.yml up
# Each process runs its threads under SCHED_FIFO at $HIL_REALTIME_PRIORITY (default 50), memory locked, each
# thread bounded by RLIMIT_RTTIME. That takes the capabilities to raise a priority (SYS_NICE) and to lock
# memory (IPC_LOCK), which a container's process holds only as root: the processes run as root in their
# containers here, with those two added to docker's defaults, and the files they write in ./runs are root's.
# (A process not run as root could use raised limits instead, `ulimits: {rtprio: 99, memlock: -1}`, where
# dockerd may raise them; a container that asks for limits its dockerd cannot set does not start.)
# Where the host refuses, each process logs one warning and runs at normal priority.
# On a kernel with real-time group scheduling (cgroup v1 with /sys/fs/cgroup/cpu/cpu.rt_runtime_us, as on
# the project's CI machines) a container's cgroup grants real-time threads no runtime unless given some:
# start dockerd with --cpu-rt-runtime (the containers' total, e.g. 500000) and set HIL_CPU_RT_RUNTIME to each
# container's share in us per second (e.g. 90000). Elsewhere (cgroup v2) leave it unset.
x-realtime: &realtime
  user: "0:0"
  environment:
    HIL_REALTIME_PRIORITY: "${HIL_REALTIME_PRIORITY:-50}"
  cap_add: [SYS_NICE, IPC_LOCK]
  cpu_rt_runtime: "${HIL_CPU_RT_RUNTIME:-0}us"

services:
  router: *realtime
  recorder: *realtime
  emulator: *realtime
  controller: *realtime
  trajectory: *realtime
