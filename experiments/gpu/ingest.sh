#!/bin/bash
# Turns what a grid.sh call with EXPORT=1 brought back into an evaluated, plotted run
# directory on this machine:  bash experiments/gpu/ingest.sh D RUN
# D is the call's files_at folder. An unsplit grid comes back as run.tgz (its small files and
# export/; before session 14 as loose files plus export.tar), evaluated here from the export.
# A SPLIT grid comes back as part-<i>.tar, each one run directory without checkpoints, which
# are evaluated one by one from their exports and joined with `sacla-jax merge` into RUN.
# Then: python -m experiments.paper --env ENV --report-only RUN --results ... --hardware ...
# (For SPLIT parts, which trained at the same time, the report's wall time is their sum:
# say in --hardware that the grid's own wall time was about the longest part's.)
set -euo pipefail
D=$1; RUN=$2
SACLA=${SACLA:-.venv/bin/sacla-jax}
[ -e "$RUN" ] && { echo "ingest: $RUN exists; choose a new run directory" >&2; exit 2; }
shopt -s nullglob
parts=("$D"/part-*.tar)
if [ -f "$D/run.tgz" ]; then  # an unsplit grid: its small files and export/
  mkdir -p "$RUN" && tar -xzf "$D/run.tgz" -C "$RUN"
  [ -d "$RUN/export" ] || { echo "ingest: $D/run.tgz has no export/ (train with EXPORT=1)" >&2; exit 2; }
  rm -f "$RUN/roa.json"  # evaluated again here, with the roa_points.npz that does not come back
  "$SACLA" evaluate "$RUN"
elif [ ${#parts[@]} -eq 0 ]; then  # the layout before run.tgz (sessions 11-14): loose files
  [ -f "$D/export.tar" ] || { echo "ingest: $D has neither run.tgz, part-*.tar nor export.tar" >&2; exit 2; }
  mkdir -p "$RUN"
  for f in config.json runs.json summary.json segments.jsonl metrics.jsonl; do [ -f "$D/$f" ] && cp "$D/$f" "$RUN/"; done
  tar -xf "$D/export.tar" -C "$RUN"
  "$SACLA" evaluate "$RUN"
else
  dirs=()
  for t in "${parts[@]}"; do
    p="$RUN.$(basename "$t" .tar)"  # RUN.part-0, ... beside RUN, kept: merge reads them
    mkdir -p "$p" && tar -xf "$t" -C "$p"
    "$SACLA" evaluate "$p"
    dirs+=("$p")
  done
  "$SACLA" merge "$RUN" "${dirs[@]}"
fi
"$SACLA" plot "$RUN"
