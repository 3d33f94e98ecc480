#!/usr/bin/env bash
# Download the wheels sacla-jax needs on a GPU host that has JAX (with CUDA) but no network:
#   bash tools/offline_wheels.sh [PYTHON_VERSION=3.12] [DIR=.whl]
# run where pip can reach an index; copy DIR and the repository to the host, and there run
#   source tools/install_offline.sh DIR [TARGET=/tmp/sacla-site]
# which installs them beside the host's own JAX without touching it. The versions are those
# of pyproject.toml's tested ranges; jax and jaxlib themselves are left out on purpose.
set -euo pipefail
PYVER="${1:-3.12}"
DIR="${2:-.whl}"
mkdir -p "$DIR"
PLATFORMS=()
for p in manylinux_2_35 manylinux_2_34 manylinux_2_31 manylinux_2_28 manylinux_2_27 manylinux_2_24 \
         manylinux_2_17 manylinux2014 manylinux_2_5 manylinux1; do
  PLATFORMS+=(--platform "${p}_x86_64")
done
PKGS=(
  flax==0.12.8 optax==0.2.9 chex==0.1.92
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 brax==0.14.2
  distrax==0.1.9 tfp-nightly==0.26.0.dev20261128 decorator cloudpickle dm-tree
  absl-py etils protobuf msgpack treescope toolz trimesh jaxopt glfw wrapt
  orbax-checkpoint==0.12.13 tensorstore==0.1.87 aiofiles humanize simplejson psutil pyyaml
  prometheus-client rich markdown-it-py mdurl pygments
)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
  "${PLATFORMS[@]}" -d "$DIR" "${PKGS[@]}"
du -sh "$DIR"
