#!/bin/bash
# The GPU rows of `make bench`, through the device tool (one H100), from the repo root:
#   run(command="bash experiments/gpu/bench.sh", carry=[".whl"])                # pendulum
#   run(command="PART=fetch bash experiments/gpu/bench.sh", carry=[".whl"])     # fetch_reach
# One part fits one 10-minute call (each training row compiles for 35-50 s on an H100):
# env rows and training rows, then the 20-run row with XLA command buffers (rows.sh runs
# each set in its own process and timeout; the output is rows.log).
if [ "${PART:-pendulum}" = pendulum ]; then
  ROWS='330||--envs pendulum --env-batches 1,4096 --runs 1,20,320;200|$CB|--skip-env --envs pendulum --runs 20'
else
  ROWS='330||--envs fetch_reach --env-batches 1,1024 --runs 1,20;200|$CB|--skip-env --envs fetch_reach --runs 20'
fi
ROWS=$ROWS exec bash experiments/gpu/rows.sh
