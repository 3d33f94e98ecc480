#!/bin/bash
# The paper grid trained by ONE process that outlives the device calls, from the repo root:
#   run(command="ENV=fetch_reach STEPS=320000 PRECISION=default bash experiments/gpu/detached.sh",
#       carry=[".whl"], timeout_s=600)
# repeated back to back (within the machine's 30-s warm period) until it reports "finished".
# The device tool kills what a command leaves running, except a process that started its own
# session (setsid) and runs as root: that one runs on until the machine goes back. So the first
# call starts `sacla-jax train` under setsid, and every call (the first too) only watches it for
# WAIT_S seconds and returns what it reached. Unlike grid.sh's one training process per call,
# it compiles once, and checkpoints, resumes and exports only when asked: about 100-150 s
# of device time that grid.sh's three Fetch calls spend on those go to training instead.
#
# Every call returns run.log (the training log's tail and the step reached) and, with
# EXPORT=1 or once training has ended, run.tgz: the small files and export/ of the latest
# checkpoint, which experiments/gpu/ingest.sh D RUN evaluates and plots here. The export is
# made beside the trainer (export_latest: GPU, else CPU) from the latest checkpoint,
# written every CKPT steps (default 80000, about one a call for Fetch; each writes the runs'
# buffers, about 1 GB for 20 Fetch runs). STOP=1 sends SIGINT: training finishes its chunk, checkpoints and
# exits, and that checkpoint is exported. Use it on the last call that device time allows,
# with WAIT_S lowered to that time less about 200 s.
# ENV, STEPS, PRECISION, SETS, METHODS, CKPT, WAIT_S (default 420), EXPORT, STOP override.
# WAIT_S=420 leaves a 600-s call room for the wheels (first call) and the export (at most
# 2 x 90 s), which do not pause the training: a short call costs nothing but the few
# seconds until the next one.
# Fetch, 320k steps, 20 runs at 210-258 steps/s with TF32: about 21-25 min of training, which
# fits a session's 30 device-minutes when the machine starts at once (session 32, an H200:
# 22:46 of training in four calls, 1,485 device seconds with the start).
# .xla_cache.tar (git-ignored; each call returns xla_cache.tar, save it under that name) holds
# compiled programs: carried, a machine of the same GPU kind and jax version skips compiling.
# Session 14's, of the 20-run Fetch grid on an H200, is 10.6 MB: with the wheels (47 MB) and
# the working tree (7.5 MB) it was just within the 64 MiB that travel; since session 32 the
# tree (17.3 MB) leaves no room for it: carry .whl alone, and the first call compiles cold.
# Each call's processes but the trainer take 10% of the GPU memory at most (setup.sh's
# device probe and the exports, while the trainer holds its default 75%).
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.1
source experiments/gpu/setup.sh
source experiments/gpu/grid_common.sh  # the compile cache, ENV/STEPS/PRECISION, train_args, return_cache
R=/tmp/grid-$ENV; PID=$R.pid; LOG=$R.log
SMALL_FILES=(config.json runs.json summary.json segments.jsonl metrics.jsonl roa.json)
# Running, and not a zombie: a trainer this call started stays its unreaped child after exiting.
alive() { [ -f "$PID" ] && [ -r "/proc/$(cat "$PID")/stat" ] && [ "$(cut -d' ' -f3 "/proc/$(cat "$PID")/stat")" != Z ]; }
# The trainer appends to metrics.jsonl as these read it: use its complete lines only.
complete_lines() { python3 -c "import sys; b = open(sys.argv[1], 'rb').read(); sys.stdout.buffer.write(b[:b.rfind(b'\n') + 1])" "$1"; }
# The latest checkpoint's export into $R/export: on the GPU first, in the 10% of its memory
# left to this call (the trainer's compile cache serves its programs; grid.sh's exports took
# about 15 s), else on the CPU (the 320-run pendulum state does not fit in 10%).
export_latest() {
  rm -rf "$R/export.new"
  for where in gpu cpu; do
    if [ $where = gpu ]; then run=(env -u JAX_PLATFORMS); else run=(env JAX_PLATFORMS=cpu); fi
    "${run[@]}" timeout 90 python3 -m sacla_jax export "$R" --out "$R/export.new" >> "$LOG" 2>&1 && break
    echo "export on the $where failed or timed out (90 s)" >> "$LOG"; rm -rf "$R/export.new"
  done
  [ -d "$R/export.new" ] && rm -rf "$R/export" && mv "$R/export.new" "$R/export"
}
reached() { [ -f "$R/metrics.jsonl" ] && complete_lines "$R/metrics.jsonl" | tail -n 1 | python3 -c "import json,sys; print(json.load(sys.stdin)['step'])" || echo 0; }

if ! alive && [ ! -f "$R/summary.json" ]; then
  train_args "$R" "${METHODS:-sac,sacla:0.5,sacla:1,polyc:0.5}" 80000  # resumes an unfinished one
  # Its own session (os.setsid, as setsid(1) may be missing from the image), and no descriptor
  # of this call's: the call can return while it runs. A process group leader (a shell with
  # job control makes every job one) cannot start a session, so it forks first; the process
  # that runs the trainer writes its own PID.
  rm -f "$PID"
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.75 python3 -c '
import os, sys
if os.getpid() == os.getpgrp() and os.fork():
    os._exit(0)
os.setsid()
open(sys.argv[1], "w").write(str(os.getpid()))
os.execvp(sys.argv[2], sys.argv[2:])' "$PID" python3 -m sacla_jax train --no-progress "${TRAIN[@]}" >> "$LOG" 2>&1 < /dev/null &
  for _ in $(seq 50); do [ -s "$PID" ] && break; sleep 0.2; done
  echo "started: python3 -m sacla_jax train --no-progress ${TRAIN[*]} (pid $(cat "$PID"))" >> "$LOG"
fi

WAIT_S=${WAIT_S:-420}
while alive && [ "$SECONDS" -lt "$WAIT_S" ]; do sleep 3; done
if alive && [ -n "${STOP:-}" ]; then
  kill -INT "$(cat "$PID")"
  while alive; do sleep 1; done
fi

if alive; then
  STATE="running, at step $(reached) of $STEPS after ${SECONDS} s of this call"
else
  STATE="ended at step $(reached) of $STEPS"; [ -f "$R/summary.json" ] && STATE="finished ($STATE)"
fi
if [ -n "${EXPORT:-}" ] || ! alive; then
  [ -d "$R/checkpoints" ] && export_latest
  SNAP=$R.snap; rm -rf "$SNAP" && mkdir -p "$SNAP"
  for f in "${SMALL_FILES[@]}"; do  # the .json files are written whole, through a rename
    [ -f "$R/$f" ] || continue
    case $f in *.jsonl) complete_lines "$R/$f" > "$SNAP/$f" ;; *) cp "$R/$f" "$SNAP/" ;; esac
  done
  [ -d "$R/export" ] && cp -r "$R/export" "$SNAP/"
  tar -czf "$OUT/run.tgz" -C "$SNAP" .
fi
return_cache
{ grep -v -e warp -e '^warning' "$LOG" | tail -n 40; echo "== $STATE"; cat "$OUT/gpu.txt"; } > "$OUT/run.log"
rm -f "$OUT/gpu.txt"
echo "$STATE"
