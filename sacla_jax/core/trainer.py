"""make_train(config) -> Trainer: all runs (methods x seeds) in a vmapped lax.scan.

The scan body is: one environment step of every run, buffer insert, one gradient step.
The global step counter is shared by the runs (they move in lockstep). Python runs only
between chunks, for progress, metrics and checkpoints. With config.runs_block >= 1 (the
CPU default) the scan is compiled for one block of runs and run once per block
(_blocked_chunk); with 0, one program vmaps over all runs, SPMD over the mesh.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

import envs
from envs.wrappers import AutoReset
from sacla_jax.core.buffer import (
    Buffer,
    Transition,
    buffer_add,
    buffer_add_and_sample,
    buffer_init,
    buffer_sample,
)
from sacla_jax.core.config import Config, ConfigError, RunHyperparams, run_hyperparams
from sacla_jax.core.sharding import (
    device_blocks,
    join_blocks,
    local_devices,
    pad_runs,
    padded_runs,
    replicated,
    runs_mesh,
    runs_sharding,
)
from sacla_jax.core.update import (
    METRIC_NAMES,
    CertTerms,
    LearnerState,
    init_learner,
    make_networks,
    make_update,
)
from sacla_jax.settings import scan_compiler_options


class Health(NamedTuple):
    """Per-run NaN/inf watch: once a loss or the observation goes non-finite, the run's
    updates stop (its parameters stay at their last finite values) and this records when
    and what; the other runs go on."""

    failed: jax.Array  # bool
    step: jax.Array  # env step at which it failed (-1: healthy)
    quantity: jax.Array  # index into HEALTH_QUANTITIES


HEALTH_QUANTITIES = METRIC_NAMES + ("observation",)


def healthy() -> Health:
    return Health(jnp.zeros((), bool), jnp.full((), -1, jnp.int32), jnp.full((), -1, jnp.int32))


def check_health(health: Health, step, metrics: dict, obs) -> Health:
    checks = [jnp.all(jnp.isfinite(metrics[name])) for name in METRIC_NAMES]
    finite = jnp.stack(checks + [jnp.all(jnp.isfinite(obs))])
    newly = ~health.failed & ~jnp.all(finite)
    return Health(
        failed=health.failed | newly,
        step=jnp.where(newly, step + 1, health.step),
        quantity=jnp.where(newly, jnp.argmin(finite).astype(jnp.int32), health.quantity),
    )


class RunState(NamedTuple):
    learner: LearnerState
    env_state: object  # brax State of the AutoReset-wrapped env
    buffer: Buffer
    key: jax.Array
    hp: RunHyperparams
    health: Health


class TrainState(NamedTuple):
    runs: RunState  # every leaf has a leading runs axis
    step: jax.Array  # env steps taken by each run (shared)


STEP_METRICS = METRIC_NAMES + ("episode_return", "episode_length", "episode_done")


class Trainer(NamedTuple):
    config: Config
    env: object
    nets: object
    mesh: object  # 1-D "runs" mesh the state is sharded over
    num_padded: int  # runs actually computed (>= config.num_runs, whole blocks on every device)
    init: object  # (key) -> TrainState
    # (TrainState, num_steps static) -> (TrainState, metrics[T, R]), the input consumed;
    # run_chunk.lower(state, num_steps) lowers the program (of one block, with runs_block)
    run_chunk: object
    update: object  # the single-run gradient step, for tests and benchmarks
    # the XLA options run_chunk is compiled with (settings.scan_compiler_options), as
    # (name, value) pairs: a Trainer stays hashable (run._make_eval caches on it)
    compiler_options: tuple
    runs_block: int = 0  # config.runs_block resolved (resolved_runs_block)


def resolved_runs_block(config: Config, backend: str | None = None) -> int:
    """config.runs_block with auto (-1) resolved: blocks of 1 run on the CPU, where the
    vmap over runs gains little (docs/performance.md), one vmap over all runs elsewhere."""
    if config.runs_block >= 0:
        return config.runs_block
    return 1 if (backend or jax.default_backend()) == "cpu" else 0


def run_keys(config: Config, key: jax.Array | None = None) -> jax.Array:
    """One key per run. A run's key depends only on its seed, so the same seed gives the
    same run whatever the other methods and seeds trained beside it."""
    seeds = [row["seed"] for row in config.runs()]
    if key is not None:
        return jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.asarray(seeds))
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))


def make_train(config: Config, env=None) -> Trainer:
    """Build (or reuse) the trainer for `config`; the same config reuses compiled code."""
    config = config.validate()
    return _make_train_cached(config) if env is None else _make_train(config, env)


@functools.lru_cache(maxsize=8)
def _make_train_cached(config: Config) -> Trainer:
    return _make_train(config, None)


def make_run_step(config: Config, env, nets, update):
    """run_step(run_state, step) -> (run_state, metrics): one env step of one run, its
    transition stored, one gradient step (kept only once learning and while healthy)."""
    action_size = env.action_size

    def run_step(rs: RunState, step) -> tuple[RunState, dict]:
        key, k_act, k_batch, k_update = jax.random.split(rs.key, 4)
        obs = rs.env_state.obs
        with jax.named_scope("act"):  # stage names for experiments/gpu/profile.py
            policy_action = nets.actor.apply(rs.learner.params.actor, obs).sample(seed=k_act)
            random_action = jax.random.uniform(k_act, (action_size,), minval=-1.0, maxval=1.0)
            action = jnp.where(step < config.learning_starts, random_action, policy_action)
        env_state = jax.named_call(env.step, name="env_step")(rs.env_state, action)
        info = env_state.info
        transition = Transition(obs, action, env_state.reward, info["next_obs"], info["terminated"])
        with jax.named_scope("buffer"):
            # Gradient steps start once `learning_starts` transitions are stored: one step
            # before SB3, which trains once num_timesteps > learning_starts (101 stored).
            # Kept, so committed results reproduce; it is one gradient step in 200k. A
            # select, not a lax.cond: the update is needed on every step after the first
            # hundred anyway, and on a GPU a cond costs a device-to-host sync per step.
            # On the CPU the same values come from buffer_add_and_sample, in the form that
            # XLA:CPU writes in place (buffer_add then buffer_sample copies buffer arrays).
            if jax.default_backend() == "cpu":
                buffer, batch = buffer_add_and_sample(rs.buffer, transition, k_batch, config.batch_size)
            else:
                buffer = buffer_add(rs.buffer, transition)
                batch = buffer_sample(buffer, k_batch, config.batch_size)
        updated, metrics = jax.named_call(update, name="update")(rs.learner, batch, rs.hp, k_update)
        learning = step + 1 >= config.learning_starts
        with jax.named_scope("keep_healthy"):
            metrics = jax.tree_util.tree_map(lambda m: jnp.where(learning, m, 0.0), metrics)
            health = check_health(rs.health, step, metrics, info["next_obs"])
            keep_new = learning & ~health.failed
            learner = jax.tree_util.tree_map(lambda new, old: jnp.where(keep_new, new, old), updated, rs.learner)
        metrics = {
            **metrics,
            "episode_return": info["last_return"],
            "episode_length": info["last_length"].astype(jnp.float32),
            "episode_done": env_state.done,
        }
        return RunState(learner, env_state, buffer, key, rs.hp, health), metrics

    return run_step


def cert_terms(config: Config, env) -> CertTerms | None:
    """The env's certificate domain for the cert methods' NLF terms; None without a cert method."""
    if not config.certificate_terms:
        return None
    raw = env.unwrapped
    if not (hasattr(raw, "certificate_domain") and hasattr(raw, "sample_certificate_states")):
        raise ConfigError(f"methods: cert needs the env's certificate domain (certificate_domain, "
                          f"sample_certificate_states), which {config.env} does not define")
    if config.true_lie_terms and not getattr(raw, "reset_to_is_exact", False):
        raise ConfigError(f"methods: true-lie steps the env from any state, but {config.env}'s reset_to "
                          "does not start exactly at a given state; use cert without true-lie there")
    lo, hi = (jnp.asarray(bound, jnp.float32) for bound in raw.certificate_domain())
    true_step = jax.vmap(lambda x, u: raw.step(raw.reset_to(x), u).obs) if config.true_lie_terms else None
    return CertTerms(raw.sample_certificate_states, lo, hi, true_step)


def _make_init(config: Config, env, nets, mesh, num_padded: int, block: int = 0):
    """(init(keys, hp=None) -> TrainState placed on the mesh, state_shardings(shape))."""
    obs_size, action_size = env.observation_size, env.action_size
    capacity = config.buffer_capacity

    cert = cert_terms(config, env)

    def init_run(key, hp: RunHyperparams) -> RunState:
        k_learner, k_env, k_run = jax.random.split(key, 3)
        learner = init_learner(nets, config, k_learner, obs_size, action_size, cert)
        return RunState(
            learner, env.reset(k_env), buffer_init(capacity, obs_size, action_size), k_run, hp, healthy()
        )

    def init(keys: jax.Array, hp: RunHyperparams) -> TrainState:
        runs = jax.vmap(init_run)(keys, hp)
        return TrainState(runs, jnp.zeros((), jnp.int32))

    def state_shardings(state_shape):
        return TrainState(
            runs=jax.tree_util.tree_map(lambda _: runs_sharding(mesh), state_shape.runs),
            step=replicated(mesh),
        )

    init_block = jax.jit(jax.vmap(init_run))

    def init_sharded(keys: jax.Array, hp: RunHyperparams | None = None) -> TrainState:
        hp = run_hyperparams(config) if hp is None else hp
        keys, hp = pad_runs((keys, hp), num_padded)
        if block >= 1 and not isinstance(keys, jax.core.Tracer):  # (under eval_shape: the same shapes below)
            # every block built by one program, as run_chunk trains it
            blocks = device_blocks(jax.device_put((keys, hp), runs_sharding(mesh)), mesh, block)
            runs = join_blocks([[init_block(*b) for b in device] for device in blocks], mesh)
            return TrainState(runs, jax.device_put(jnp.zeros((), jnp.int32), replicated(mesh)))
        shardings = state_shardings(jax.eval_shape(init, keys, hp))
        # Built by jit with the chunk's shardings: every leaf gets its own buffer (the
        # chunk donates its input) and the same placement as the chunk's outputs, so the
        # chunk compiles once.
        return jax.jit(init, out_shardings=shardings)(keys, hp)

    return init_sharded, state_shardings


def _scan_steps(run_step, state: TrainState, num_steps: int):
    """num_steps steps of every run of `state` (vmapped), scanned: (state, metrics [T, R])."""

    def scan_body(state: TrainState, _):
        runs, metrics = jax.vmap(run_step, in_axes=(0, None))(state.runs, state.step)
        return TrainState(runs, state.step + 1), metrics

    return jax.lax.scan(scan_body, state, None, length=num_steps)


def _jit_chunk(run_step, chunk_shardings, compiler_options: tuple):
    """run_chunk(state, num_steps) -> (state, metrics [T, R]): the scanned, vmapped steps,
    jitted with the state donated and laid out over the mesh."""

    def run_chunk(state: TrainState, num_steps: int):
        return _scan_steps(run_step, state, num_steps)

    return jax.jit(
        run_chunk,
        static_argnums=1,
        donate_argnums=0,
        in_shardings=(chunk_shardings[0],),
        out_shardings=chunk_shardings,
        compiler_options=dict(compiler_options),
    )


def _jit_block_chunk(run_step, compiler_options: tuple):
    """block_chunk(runs, step, num_steps) -> (runs, metrics [T, block]): the scanned,
    vmapped steps of one block of runs on one device, the block donated."""

    def run_chunk(runs: RunState, step, num_steps: int):  # named as the unblocked one (logs, profiles)
        final, metrics = _scan_steps(run_step, TrainState(runs, step), num_steps)
        return final.runs, metrics

    return jax.jit(run_chunk, static_argnums=2, donate_argnums=0, compiler_options=dict(compiler_options))


def _blocked_chunk(block_chunk, mesh, block: int):
    """run_chunk(state, num_steps) -> (state, metrics [T, R]) for config.runs_block >= 1.

    Each device's runs are cut into blocks of `block` runs, and every block is trained by
    the same single-device program (block_chunk), one call per block (dispatched
    asynchronously, so the devices run side by side). A run thus meets the same compiled
    code whatever the number of runs and devices. With one program vmapped over all runs,
    a run gets other bits for other run or device counts: XLA's CPU backend picks kernels
    by shape (YNNPACK reductions for a vmapped axis of 4 or more, other dots for a
    squeezed axis of 1, vectorised transcendentals with scalar tails), and a program's
    fusions (an FMA contracted inside one) differ between programs of other shapes and
    between the SPMD-partitioned program and the plain one. The input state is consumed."""

    def run_chunk(state: TrainState, num_steps: int):
        blocks = device_blocks(state.runs, mesh, block)
        steps = {shard.device: shard.data for shard in state.step.addressable_shards}
        if any(len(device) > 1 for device in blocks):  # the blocks are copies: free the input
            for leaf in jax.tree_util.tree_leaves(state.runs):
                leaf.delete()
        out = [[block_chunk(b, steps[d], num_steps) for b in device]
               for d, device in zip(local_devices(mesh), blocks, strict=True)]
        runs = join_blocks([[o[0] for o in device] for device in out], mesh, 0)
        metrics = join_blocks([[o[1] for o in device] for device in out], mesh, 1)
        return TrainState(runs, state.step + num_steps), metrics

    def lower(state: TrainState, num_steps: int):
        """block_chunk lowered for one block on the first device (state may be shapes)."""
        device = jax.sharding.SingleDeviceSharding(mesh.devices.flat[0])
        like = lambda x: jax.ShapeDtypeStruct((block, *x.shape[1:]), x.dtype, sharding=device)
        step = jax.ShapeDtypeStruct((), jnp.int32, sharding=device)
        return block_chunk.lower(jax.tree_util.tree_map(like, state.runs), step, num_steps)

    run_chunk.lower = lower
    return run_chunk


def _make_train(config: Config, env) -> Trainer:
    env = AutoReset(env if env is not None else envs.make(config.env))
    nets = make_networks(config, env.observation_size, env.action_size)
    update = make_update(nets, config, jax.vmap(env.unwrapped.equilibrium), env.action_size, cert_terms(config, env))
    mesh = runs_mesh(config.num_runs, config.max_devices)
    block = resolved_runs_block(config)
    num_padded = padded_runs(config.num_runs, mesh, block)
    init_sharded, state_shardings = _make_init(config, env, nets, mesh, num_padded, block)
    compiler_options = tuple(scan_compiler_options(block or num_padded // mesh.size, jax.default_backend()).items())
    run_step = make_run_step(config, env, nets, update)
    if block >= 1:
        run_chunk = _blocked_chunk(_jit_block_chunk(run_step, compiler_options), mesh, block)
    else:
        state_shape = jax.eval_shape(init_sharded, run_keys(config))
        chunk_shardings = (state_shardings(state_shape), NamedSharding(mesh, PartitionSpec(None, "runs")))
        run_chunk = _jit_chunk(run_step, chunk_shardings, compiler_options)
    return Trainer(
        config=config,
        env=env,
        nets=nets,
        mesh=mesh,
        num_padded=num_padded,
        init=init_sharded,
        run_chunk=run_chunk,
        update=update,
        compiler_options=compiler_options,
        runs_block=block,
    )


def summarize_chunk(metrics: dict, first_learning_index: int, num_runs: int) -> list[dict]:
    """Per-run means over a chunk of stacked step metrics [T, R] (host side); padding
    runs beyond num_runs are dropped. Update metrics average the chunk's steps from index
    first_learning_index on (the steps before learning_starts log zeros, which would dilute
    the first learning chunk's means), and are NaN when no step of the chunk learned."""
    host = jax.device_get(metrics)
    start = max(0, first_learning_index)
    rows = []
    for r in range(num_runs):
        learned = {name: host[name][start:, r] for name in METRIC_NAMES}
        row = {name: float(v.mean()) if v.size else float("nan") for name, v in learned.items()}
        row["episode_return"] = float(host["episode_return"][-1, r])
        row["episode_length"] = float(host["episode_length"][-1, r])
        row["episodes"] = int(host["episode_done"][:, r].sum())
        rows.append(row)
    return rows
