"""Shared fixtures. Compiled functions are module- or session-scoped: XLA on this CPU is slow."""

import jax
import pytest

import envs
import sacla_jax

sacla_jax.configure()  # before any JAX computation: one CPU device per core, as the CLI has


@pytest.fixture(scope="session")
def pendulum():
    return envs.make("pendulum")


@pytest.fixture(scope="session")
def pendulum_rollout(pendulum):
    """jit(rollout)(state, actions[T,1]) -> (obs[T,4], terminated[T], truncated[T])."""

    def rollout(state, actions):
        def body(s, a):
            s = pendulum.step(s, a)
            return s, (s.obs, s.info["terminated"], s.info["truncated"])

        return jax.lax.scan(body, state, actions)[1]

    return jax.jit(rollout)


# The tiny training configuration shared by the training, ROA and plotting tests: one
# compile per test session (make_train caches the compiled program per config).
TINY = dict(
    total_steps=300,
    learning_starts=100,
    batch_size=32,
    actor_hidden=(16,),
    critic_hidden=(16,),
    nlf_hidden=(8,),
    wm_hidden=(8,),
    log_every=150,
    checkpoint_every=150,
    # One program over all runs: it compiles once, where blocks compile once per device.
    # The blocked layout (the CPU's default) is checked by tests/core/test_blocks.py and,
    # at full size, by the slow layout test in tests/test_faults.py.
    runs_block=0,
)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A finished run directory: sac and sacla:0.5 x 2 seeds, 300 steps (read-only for tests)."""
    from sacla_jax.core.config import preset
    from sacla_jax.train import train

    out = tmp_path_factory.mktemp("runs") / "tiny"
    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    train(config, out, progress=False, log=lambda *a: None)
    return out


@pytest.fixture
def lock_holder():
    """lock_holder(run_dir, role="train") -> a live process (Popen) that holds that run_lock
    until killed: what another trainer, evaluate or `parts` sees while one runs. Killed at
    the test's end."""
    import subprocess
    import sys

    script = ("import sys, time\n"
              "from sacla_jax.rundir.lock import hold\n"
              "with hold(sys.argv[1], RuntimeError, role=sys.argv[2]):\n"
              "    print('held', flush=True)\n"
              "    time.sleep(120)\n")
    procs = []

    def start(run_dir, role="train"):
        proc = subprocess.Popen([sys.executable, "-c", script, str(run_dir), role], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline() == "held\n", proc.stderr.read()
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()
