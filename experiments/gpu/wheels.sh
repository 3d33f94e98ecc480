#!/bin/bash
# Fills .whl/ (git-ignored) with the cp312 x86-64 wheels that a GPU image with only JAX lacks
# (the device tool's), for setup.sh to install there. Run from the repo root, where pip can
# reach an index:  bash experiments/gpu/wheels.sh
# mujoco-mjx is repacked without its 6.5 MB test_data/ so that the tree and the wheels stay
# under the device tool's 64 MiB per call.
set -euo pipefail
D=.whl
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
mkdir -p "$D"
PLATFORMS=()
for p in manylinux_2_35 manylinux_2_34 manylinux_2_31 manylinux_2_28 manylinux_2_27 manylinux_2_24 \
         manylinux_2_17 manylinux2014 manylinux_2_5 manylinux1; do
  PLATFORMS+=(--platform "${p}_x86_64")
done
# Pinned: the versions run with jax 0.11.2 on the device image (sessions 11-12). Unpinned: small
# pure-Python dependencies, taken at their newest.
PKGS=(
  flax==0.12.8 optax==0.2.9 chex==0.1.92
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 brax==0.14.2
  distrax==0.1.9 tfp-nightly==0.26.0.dev20261128 decorator cloudpickle dm-tree
  absl-py etils protobuf msgpack treescope toolz trimesh jaxopt glfw wrapt
  orbax-checkpoint==0.12.13 tensorstore==0.1.87 aiofiles humanize simplejson psutil pyyaml
  prometheus-client
)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${PLATFORMS[@]}" -d "$D" "${PKGS[@]}"
for w in "$D"/mujoco_mjx-*.whl; do
  # (grep -c, not -q: -q closes the pipe early and pipefail then fails the test)
  if [ "$(unzip -l "$w" | grep -c 'mujoco/mjx/test_data/')" -gt 0 ]; then
    zip -q -d "$w" 'mujoco/mjx/test_data/*'
  fi
done
du -sh "$D"
