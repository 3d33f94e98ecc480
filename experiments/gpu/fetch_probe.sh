#!/bin/bash
# One device call on the Fetch step at 20 runs, TF32, from the repo root (carry .whl):
#   run(command="bash experiments/gpu/fetch_probe.sh", carry=[".whl"], timeout_s=600)
# 1. the profile, by stage and by kernel (profile.log, profile.json), unless PROFILE_S=0;
# 2. a bench row per name in VARIANTS (space-separated, default "base chol"), each its own
#    process under ROW_S seconds: base is the code as it is; chol solves with jax.scipy's
#    Cholesky (cuSOLVER on a GPU) in place of envs/newton.spd_solve, patched in before the
#    env is built (bench.log). Session 31 measured chol at 0.41x, and an unrolled
#    body-by-body kinematics (since removed, commit f71e0ee has it) at 0.99x: a new
#    candidate goes in as one more variant here.
# Session 31, one H100 from cold: 168 s for the profile, about 175 s a row (a cold compile of
# 85-111 s, the matmul probe, a warm-up chunk and 3 timed chunks): ROW_S defaults to 220.
source experiments/gpu/setup.sh
P="--env fetch_reach --runs 20 --precision default"
if [ "${PROFILE_S:-280}" != 0 ]; then
  timeout "${PROFILE_S:-280}" python3 -m experiments.gpu.profile $P --top 60 --json "$OUT/profile.json" > "$OUT/profile.log" 2>&1
  echo "## profile exit $? after $SECONDS s" >> "$OUT/profile.log"
fi
for variant in ${VARIANTS:-base chol}; do
  echo "## bench $variant" >> "$OUT/bench.log"
  timeout "${ROW_S:-220}" python3 -c '
import sys
import jax.scipy.linalg as sl
import envs.fetch_reach as f
import envs.newton as n
if sys.argv[1] == "chol":  # cuSOLVER batched Cholesky instead of the unrolled one
    def chol(a, b):
        return sl.cho_solve(sl.cho_factor(a, lower=True), b)
    n.spd_solve = f.spd_solve = chol
from sacla_jax.bench import main
sys.exit(main(sys.argv[2:]))' "$variant" --skip-env --envs fetch_reach --runs 20 --precision default --chunk 200 --chunks 3 >> "$OUT/bench.log" 2>&1
  echo "## exit $? after $SECONDS s" >> "$OUT/bench.log"
done
cat "$OUT/gpu.txt" >> "$OUT/bench.log" && rm "$OUT/gpu.txt"
