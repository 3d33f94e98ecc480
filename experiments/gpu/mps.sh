# Sourced by grid.sh (SPLIT): start_mps starts a private CUDA MPS daemon (so the kernels
# of several processes can run on the GPU at the same time, where without it they time-slice)
# and checks it with one JAX client; on failure it quits the daemon again and returns 1.
# Stop it with: echo quit | nvidia-cuda-mps-control
start_mps() {  # a private MPS daemon, checked by one JAX client; quit again on failure
  command -v nvidia-cuda-mps-control > /dev/null || { echo "no nvidia-cuda-mps-control"; return 1; }
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps-log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  if nvidia-cuda-mps-control -d; then
    if timeout 90 python3 -c "import jax, jax.numpy as jnp; print('MPS client ok', jnp.ones(4).sum(), jax.devices())"; then
      return 0
    fi
    echo "MPS client test failed"; echo quit | nvidia-cuda-mps-control
  else
    echo "MPS daemon did not start"
  fi
  # later processes must not look for the daemon
  unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY; return 1
}
