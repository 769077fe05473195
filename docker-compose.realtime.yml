# Real-time priority for every process (docs/concepts/processes.md, "Real-time priority"), opted into with
# this file on top of another:
#   docker compose -f docker-compose.yml -f docker-compose.realtime.yml up
#   HIL_REALTIME_PRIORITY=70 docker compose -f docker-compose.yml -f docker-compose.realtime.yml up
# Each process runs its threads under SCHED_FIFO at $HIL_REALTIME_PRIORITY (default 50), memory locked, each
# thread bounded by RLIMIT_RTTIME. It needs the capability to raise its priority (SYS_NICE) and to lock
# memory (IPC_LOCK), and the limits that allow them (rtprio, memlock). Where the host refuses, each process
# logs one warning and runs at normal priority.
# On a kernel with real-time group scheduling (cgroup v1 with /sys/fs/cgroup/cpu/cpu.rt_runtime_us, as on
# the project's CI machines) a container's cgroup grants real-time threads no runtime unless given some:
# start dockerd with --cpu-rt-runtime (the containers' total, e.g. 500000) and set HIL_CPU_RT_RUNTIME to each
# container's share in us per second (e.g. 90000). Elsewhere (cgroup v2) leave it unset.
x-realtime: &realtime
  environment:
    HIL_REALTIME_PRIORITY: "${HIL_REALTIME_PRIORITY:-50}"
  cap_add: [SYS_NICE, IPC_LOCK]
  ulimits:
    rtprio: 99
    memlock: -1
  cpu_rt_runtime: "${HIL_CPU_RT_RUNTIME:-0}us"

services:
  router: *realtime
  recorder: *realtime
  emulator: *realtime
  controller: *realtime
  trajectory: *realtime
