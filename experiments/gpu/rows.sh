#!/bin/bash
# Chosen GPU bench rows through the device tool, each in its own process with its own
# timeout, so a row that runs long cannot take the others' output with it:
#   run(command="ROWS='150||--skip-env --envs pendulum --runs 20 --precision default;150|$CB|--skip-env --envs pendulum --runs 20' bash experiments/gpu/rows.sh", carry=[".whl"])
# ROWS: ';'-separated "SECONDS|XLA_FLAGS|bench arguments"; $CB in XLA_FLAGS stands for XLA
# command buffers (CUDA graphs) with while loops and conditionals captured too, so the
# scanned training loop runs without a host round trip per step. Every row gets
# --chunk 200 --chunks 3 unless its arguments give others. All rows, and the GPU line,
# go to rows.log. bench.sh holds the standard row sets.
source experiments/gpu/setup.sh
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
IFS=';' read -ra rows <<< "$ROWS"
for row in "${rows[@]}"; do
  IFS='|' read -r secs flags args <<< "$row"
  flags=${flags//\$CB/$CB}
  echo "## bench $args   XLA_FLAGS='$flags'" >> "$OUT/rows.log"
  XLA_FLAGS="$flags" timeout "$secs" python3 -m sacla_jax.bench --chunk 200 --chunks 3 $args >> "$OUT/rows.log" 2>&1
  echo "## exit $? after $SECONDS s" >> "$OUT/rows.log"
done
cat "$OUT/gpu.txt" >> "$OUT/rows.log" && rm "$OUT/gpu.txt"
