#!/bin/bash
# A/B of two code versions on one GPU machine in one device call: the bench row ARGS for the
# baseline in _base/ and for the working tree, alternating REPS times, each process under
# its own timeout. Timings from different machines or calls are not comparable (session 9
# saw 1.5x between two H200 calls with the same code), so the baseline runs in the same call.
#   here:   git archive REF sacla_jax envs | (rm -rf _base && mkdir _base && tar -x -C _base)
#   then:   run(command="ARGS='--envs pendulum --skip-env --runs 320 --precision default' bash experiments/gpu/ab.sh", carry=[".whl"])
# TOOL=profile runs `python3 -m experiments.gpu.profile ARGS --hlo $OUT/<side>-<rep>.hlo`
# instead of the bench (archive experiments/ into _base/ too).
# _base/ is an untracked folder, so it travels with the working tree; delete it afterwards.
# The baseline runs with _base/ as its working directory: `python -m` puts the working
# directory first on sys.path, so PYTHONPATH alone cannot choose the package version.
source experiments/gpu/setup.sh
[ -d _base/sacla_jax ] || { echo "no _base/sacla_jax: see the top of $0" > "$OUT/ab.log"; exit 1; }
REPS=${REPS:-2}; SECS=${SECS:-120}; TOOL=${TOOL:-bench}
for rep in $(seq "$REPS"); do
  for side in base new; do
    if [ "$TOOL" = profile ]; then
      cmd="experiments.gpu.profile $ARGS --hlo $OUT/$side-$rep.hlo"
    else
      cmd="sacla_jax.bench --chunk 200 --chunks 3 $ARGS"
    fi
    echo "## $side rep $rep: $cmd" >> "$OUT/ab.log"
    if [ "$side" = base ]; then
      (cd _base && PYTHONPATH=/tmp/site:$PWD timeout "$SECS" python3 -m $cmd) >> "$OUT/ab.log" 2>&1
    else
      timeout "$SECS" python3 -m $cmd >> "$OUT/ab.log" 2>&1
    fi
    echo "## exit $? after $SECONDS s" >> "$OUT/ab.log"
  done
done
cat "$OUT/gpu.txt" >> "$OUT/ab.log" && rm "$OUT/gpu.txt"
