# Sourced by grid.sh and detached.sh (after setup.sh): what both need to train the paper grid.
# The compile cache: /tmp/xla_cache, filled once per machine from a carried .xla_cache.tar.
export SACLA_JAX_CACHE=/tmp/xla_cache
mkdir -p "$SACLA_JAX_CACHE"
if [ -f .xla_cache.tar ] && [ ! -f "$SACLA_JAX_CACHE/.unpacked" ]; then
  tar -xf .xla_cache.tar -C "$SACLA_JAX_CACHE" && touch "$SACLA_JAX_CACHE/.unpacked"
fi
ENV=${ENV:-pendulum}; STEPS=${STEPS:-200000}; PRECISION=${PRECISION:-highest}

# train_args RUN_DIR METHODS CKPT_DEFAULT: sets TRAIN to the `sacla-jax train` arguments, a
# resume when an earlier process of this (warm) machine started RUN_DIR.
train_args() {
  if [ -f "$1/config.json" ]; then
    TRAIN=(--resume "$1")
  else
    TRAIN=(--env "$ENV" --methods "$2" --seeds 5 --steps "$STEPS" --out "$1"
           --set checkpoint_every="${CKPT:-$3}" --set matmul_precision="$PRECISION" $SETS)
  fi
}

# The compile cache back as $OUT/xla_cache.tar, when under the tool's 16 MiB a file.
return_cache() {
  tar -cf "$OUT/xla_cache.tar" -C "$SACLA_JAX_CACHE" . && [ "$(stat -c %s "$OUT/xla_cache.tar")" -gt 16000000 ] \
    && rm "$OUT/xla_cache.tar"
  return 0
}
