#!/bin/bash
# Chosen GPU bench rows through the device tool, each in its own process with its own
# timeout, so a row that runs long cannot take the others' output with it:
#   run(command="ROWS='150||--envs pendulum --runs 20 --precision default;150|$CB|--envs pendulum --runs 20' bash experiments/gpu/rows.sh", carry=[".whl"])
# ROWS: ';'-separated "SECONDS|XLA_FLAGS|bench arguments" ($CB below is the command-buffer
# flag). Every row gets --skip-env --chunk 200 --chunks 3 unless its arguments override them.
# All rows, and the GPU line, go to rows.log.
source experiments/gpu/setup.sh
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
IFS=';' read -ra rows <<< "$ROWS"
for row in "${rows[@]}"; do
  IFS='|' read -r secs flags args <<< "$row"
  flags=${flags//\$CB/$CB}
  echo "## bench $args   XLA_FLAGS='$flags'" >> "$OUT/rows.log"
  XLA_FLAGS="$flags" timeout "$secs" python3 -m sacla_jax.bench --skip-env --chunk 200 --chunks 3 $args >> "$OUT/rows.log" 2>&1
  echo "## exit $? after $SECONDS s" >> "$OUT/rows.log"
done
cat "$OUT/gpu.txt" >> "$OUT/rows.log" && rm "$OUT/gpu.txt"
