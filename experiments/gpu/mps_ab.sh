#!/bin/bash
# One device call (carry .whl): is a grid faster trained as parts side by side (grid.sh SPLIT)?
#   run(command="bash experiments/gpu/mps_ab.sh", carry=[".whl"])
# Bench rows (TF32, training step only) of ENV at RUNS runs in one process; then PARTS
# processes of RUNS/PARTS runs each, started together under CUDA MPS; then the same without
# MPS (time-sliced). Compare the one process's run-steps/s with the sum over the parts (their
# timed chunks overlap, as they start together and compile alike). UNROLL sets
# envs.fetch_reach.GPU_UNROLL (1 compiles in about 34 s, the default 5 in about 83 s).
# Output: ab.log.
source experiments/gpu/setup.sh
source experiments/gpu/mps.sh
ENV=${ENV:-fetch_reach}; RUNS=${RUNS:-20}; PARTS=${PARTS:-4}; UNROLL=${UNROLL:-1}
bench() {  # bench SECONDS ARGS...: one bench process under a timeout
  local limit=$1; shift
  timeout "$limit" python3 -c "import sys, envs.fetch_reach as f; f.GPU_UNROLL=$UNROLL; from sacla_jax.bench import main; sys.exit(main(sys.argv[1:]))" \
    --skip-env --envs "$ENV" --precision default --chunk "${CHUNK:-400}" --chunks "${CHUNKS:-3}" "$@" 2>&1 | grep -v warp
}
side_by_side() {  # PARTS bench processes at once, each with its share of the GPU memory
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $PARTS, 3))")
  export XLA_PYTHON_CLIENT_MEM_FRACTION
  for i in $(seq 1 "$PARTS"); do bench "${PART_S:-200}" --runs $((RUNS / PARTS)) > "$OUT/part-$i.log" & done
  wait
  for i in $(seq 1 "$PARTS"); do echo "-- part $i"; tail -6 "$OUT/part-$i.log"; rm "$OUT/part-$i.log"; done
  unset XLA_PYTHON_CLIENT_MEM_FRACTION
}
{
  echo "== one process, $RUNS runs"
  bench "${ONE_S:-150}" --runs "$RUNS"
  echo "== $PARTS processes of $((RUNS / PARTS)) runs each, under MPS"
  if start_mps; then
    side_by_side
    echo quit | nvidia-cuda-mps-control
    unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
  fi
  echo "== $PARTS processes of $((RUNS / PARTS)) runs each, no MPS (time-sliced)"
  side_by_side
} >> "$OUT/ab.log" 2>&1
cat "$OUT/gpu.txt" >> "$OUT/ab.log" && rm "$OUT/gpu.txt"
