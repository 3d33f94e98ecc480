#!/bin/bash
# The paper grid on one GPU through the device tool, from the repo root:
#   run(command="bash experiments/gpu/grid.sh", carry=[".whl"])
# Trains 4 methods x 5 seeds in one program, evaluates, and returns the small files of the
# run directory (not the checkpoints) as run.tgz (with export/ when EXPORT=1); unpacked into
# a run directory here (experiments/gpu/ingest.sh does it), `sacla-jax plot` and
# `python -m experiments.paper --report-only` then run on the CPU. Training gets TRAIN_S
# seconds: at the limit it is sent SIGINT, finishes the chunk in flight, checkpoints, and the
# evaluation uses that checkpoint (the report then states the step reached). What time is
# left after the evaluation goes to the pendulum bench rows for 320 and 1 runs.
# ENV, STEPS, PRECISION, SETS, TRAIN_S, EVAL_S and METHODS override. A run's key depends
# only on its seed, so the grid can be split by METHODS over several calls (each within the
# 10-minute limit) and joined afterwards with `sacla-jax merge`: the runs are the same.
# The halves are one program (methods are data), so the XLA cache of the first comes back as
# xla_cache.tar; saved as .xla_cache.tar (git-ignored) and carried, the second skips compiling.
# Fixed costs on an H100 (session 8, 20 pendulum runs, TF32): about 47 s to compile the training
# step, 35 s to compile the in-training evaluation at the first eval_every, and about 55 s for
# `evaluate` with its own compile: keep EVAL_S at 80 or more (50 was too little; the run then
# comes back without roa.json), or leave it unset and set TOTAL_S to the call's timeout less
# about 15 s: the evaluation may then use all the time left.
# BENCH (bench arguments) and BENCH_XLA (XLA_FLAGS) choose the bench rows run in the time left
# before TOTAL_S seconds (default 585; lower it when less device time is left).
# A grid longer than one call is better trained by experiments/gpu/detached.sh: one training
# process that outlives the calls, so it compiles once and never resumes. grid.sh can do it
# too (Fetch: 320k steps at 210-258 steps/s for 20 runs with TF32, about 21-25 min) over
# several calls on the same warm machine: the run directory
# (/tmp/grid-ENV) and the compile cache stay there between calls, and a call that finds the
# run directory resumes it. Send the next call within the machine's 30 s warm period, each as
#   ENV=fetch_reach STEPS=320000 PRECISION=default CKPT=1000000 TRAIN_S=500 EVAL_S=0 TOTAL_S=0 EXPORT=1
# (lower TRAIN_S on the last call, to the device time left less about 90 s). EXPORT=1 on every
# call (about 15 s) keeps what each call reached, in case the machine is lost before the next.
# TRAIN_S=500 leaves the 600-s call room for the wheels, the stop's checkpoint (the 20 runs'
# buffers, about 1 GB), the export and the copies; session 14's TRAIN_S=530 with a 60-s
# evaluation ran past the limit. With D the call's files_at folder, here:
#   bash experiments/gpu/ingest.sh D runs/fetch_gpu     # evaluate (about 10 min here), plot
#   python -m experiments.paper --env fetch_reach --report-only runs/fetch_gpu --results experiments/results/fetch_reach.md ...
# Session 14 (H200): the 20-run grid reached 97k steps in a cold call (TRAIN_S=530) and 82k more in
# the next (TRAIN_S=390, compile cache warm), at least 183 and 210 steps/s. Whole-session device
# time is 30 min with the start, so 320k fits only when the machine starts at once.
# Checkpoints need orbax-checkpoint and tensorstore among the wheels (.whl).
# A stop (SIGINT at TRAIN_S) always checkpoints, so CKPT only sets the in-between checkpoints,
# each of which writes every run's full buffer.
# SPLIT="sac,sacla:0.5|sacla:1,polyc:0.5" trains the parts as separate processes side by side
# on the one GPU, under CUDA MPS (unsplit when MPS does not start). MEASURED SLOWER, do not use
# it for the grid: in session 14 on an H200, SPLIT="sac|sacla:0.5|sacla:1|polyc:0.5" (4 parts of 5
# runs) reached 53k steps per part in a cold 520-s call, about 2,040 run-steps/s, where the
# unsplit 20 runs reached 97k in the next cold 530-s call, about 3,660: the split ran at 0.56x.
# Four 5-run programs do not fill the GPU better than one 20-run program. It is kept for
# sweeps whose parts differ in shape. Each part's small files and export come back as
# part-<i>.tar (the tool returns at most 8 files, so at most 6 parts);
# experiments/gpu/ingest.sh evaluates each here and joins them with `sacla-jax merge`. Every
# part gets 0.9 / parts of the GPU memory.
source experiments/gpu/setup.sh
source experiments/gpu/grid_common.sh  # the compile cache, ENV/STEPS/PRECISION, train_args, return_cache
SMALL_FILES=(config.json runs.json summary.json segments.jsonl metrics.jsonl roa.json roa_points.npz)

train_part() {  # train_part RUN_DIR METHODS: train (or resume) one run directory
  local R=$1 TRAIN
  train_args "$R" "$2" 50000
  timeout -s INT -k 60 "${TRAIN_S:-450}" python3 -m sacla_jax train --no-progress "${TRAIN[@]}"
  # EXPORT=1: the actor, NLF and WM parameters come back (a few MB, where the checkpoint
  # holds every run's buffer), so `sacla-jax evaluate` can run on another machine.
  if [ -n "${EXPORT:-}" ]; then rm -rf "$R/export" && python3 -m sacla_jax export "$R"; fi
}

source experiments/gpu/mps.sh  # start_mps

# A split grid already on this (warm) machine resumes split; an unsplit one resumes unsplit.
# (If MPS fails on a later call, a split grid still resumes split, time-sliced.)
MODE=one
if [ -n "${SPLIT:-}" ] && [ ! -f "/tmp/grid-$ENV/config.json" ]; then
  if start_mps >> "$OUT/run.log" 2>&1; then
    MODE=split; trap 'echo quit | nvidia-cuda-mps-control' EXIT
  elif [ -f "/tmp/grid-$ENV-0/config.json" ]; then
    MODE=split
  fi
fi
if [ "$MODE" = split ]; then
  IFS='|' read -r -a PARTS <<< "$SPLIT"
  export XLA_PYTHON_CLIENT_MEM_FRACTION
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / ${#PARTS[@]}, 3))")
  for i in "${!PARTS[@]}"; do
    (set -x; train_part "/tmp/grid-$ENV-$i" "${PARTS[$i]}") > "$OUT/part-$i.log" 2>&1 &
  done
  wait
  for i in "${!PARTS[@]}"; do
    R=/tmp/grid-$ENV-$i
    names=()
    for f in "${SMALL_FILES[@]}" export; do [ -e "$R/$f" ] && names+=("$f"); done
    tar -cf "$OUT/part-$i.tar" -C "$R" "${names[@]}"
    { echo "== part $i: ${PARTS[$i]}"; grep -v '^+' "$OUT/part-$i.log"; } >> "$OUT/run.log"
    rm "$OUT/part-$i.log"
  done
else
  R=/tmp/grid-$ENV
  {
    set -x
    train_part "$R" "${METHODS:-sac,sacla:0.5,sacla:1,polyc:0.5}"
    # EVAL_S caps the evaluation; unset, it may use all the time left before TOTAL_S, and is
    # skipped when under 60 s are left (an evaluation cut short returns nothing, and session
    # 14's forced 60 s pushed a call past its limit); 0 skips it (a call that only trains on).
    EVAL=${EVAL_S:-$(( ${TOTAL_S:-585} - SECONDS ))}
    if [ "$EVAL" -ge 60 ] || { [ -n "${EVAL_S:-}" ] && [ "$EVAL_S" != 0 ]; }; then
      timeout "$EVAL" python3 -m sacla_jax evaluate "$R"
    else
      echo "evaluation skipped (EVAL_S=${EVAL_S:-unset}, $EVAL s left before TOTAL_S)"
    fi
  } >> "$OUT/run.log" 2>&1
  # One archive, so that the tool's 8-file limit never drops a file: the small files and the
  # export. roa_points.npz comes back beside it when under 16 MiB (Fetch's 20 runs: 40 MB).
  names=()
  for f in "${SMALL_FILES[@]}" export; do [ -e "$R/$f" ] && [ "$f" != roa_points.npz ] && names+=("$f"); done
  tar -czf "$OUT/run.tgz" -C "$R" "${names[@]}"
  [ -f "$R/roa_points.npz" ] && [ "$(stat -c %s "$R/roa_points.npz")" -lt 16000000 ] && cp "$R/roa_points.npz" "$OUT/"
fi
return_cache
LEFT=$((${TOTAL_S:-585} - SECONDS))
if [ "$LEFT" -gt 80 ]; then
  XLA_FLAGS="${BENCH_XLA:-}" timeout "$LEFT" python3 -m sacla_jax.bench \
    ${BENCH:---envs pendulum --skip-env --runs 320,1 --chunks 3} >> "$OUT/run.log" 2>&1
fi
# The device tool returns at most 8 files: the GPU line goes into run.log.
cat "$OUT/gpu.txt" >> "$OUT/run.log" && rm "$OUT/gpu.txt"
