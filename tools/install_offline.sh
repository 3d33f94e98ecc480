#!/usr/bin/env bash
# Install the wheels of tools/offline_wheels.sh on a GPU host that already has JAX, without
# touching its jax and jaxlib:   source tools/install_offline.sh .whl [TARGET=/tmp/sacla-site]
# (sourced: it exports PYTHONPATH so that `python -m sacla_jax ...` runs from this checkout).
DIR="${1:-.whl}"
TARGET="${2:-/tmp/sacla-site}"
if [ ! -f "$TARGET/.installed" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$TARGET" "$DIR"/*.whl \
    && touch "$TARGET/.installed" || { echo "install_offline: pip failed" >&2; return 1 2>/dev/null || exit 1; }
fi
export PYTHONPATH="$TARGET:$PWD${PYTHONPATH:+:$PYTHONPATH}"
python3 -c "import jax, sacla_jax; print('sacla-jax', sacla_jax.__version__, 'on jax', jax.__version__, jax.devices())"
