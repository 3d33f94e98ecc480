#!/bin/bash
# The GPU rows of `make bench`, through the device tool (one H100), from the repo root:
#   run(command="bash experiments/gpu/bench.sh", carry=[".whl"])                # pendulum
#   run(command="PART=fetch bash experiments/gpu/bench.sh", carry=[".whl"])     # fetch_reach
# One part fits one 10-minute call (each training row compiles for 35-50 s on an H100).
# Each step has its own timeout so one slow step cannot take the others' logs with it.
# CB: XLA command buffers (CUDA graphs) with while loops and conditionals captured too,
# so the scanned training loop runs without a host round trip per step.
source experiments/gpu/setup.sh
B="python3 -m sacla_jax.bench --chunk 200 --chunks 3"
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
if [ "${PART:-pendulum}" = pendulum ]; then
  timeout 330 $B --envs pendulum --env-batches 1,4096 --runs 1,20,320 > "$OUT/pend.log" 2>&1
  XLA_FLAGS=$CB timeout 200 $B --envs pendulum --skip-env --runs 20 > "$OUT/pend_cmdbuf.log" 2>&1
else
  timeout 330 $B --envs fetch_reach --env-batches 1,1024 --runs 1,20 > "$OUT/fetch.log" 2>&1
  XLA_FLAGS=$CB timeout 200 $B --envs fetch_reach --skip-env --runs 20 > "$OUT/fetch_cmdbuf.log" 2>&1
fi
