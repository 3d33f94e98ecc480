"""make_train(config) -> Trainer: all runs (methods x seeds) in one vmapped lax.scan.

The scan body is: one environment step of every run, buffer insert, one gradient step.
The global step counter is shared by the runs (they move in lockstep). Python runs only
between chunks, for progress, metrics and checkpoints.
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
from sacla_jax.core.sharding import pad_runs, padded_runs, replicated, runs_mesh, runs_sharding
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
    num_padded: int  # runs actually computed (>= config.num_runs, a multiple of the mesh)
    init: object  # (key) -> TrainState
    run_chunk: object  # jit (TrainState, num_steps static) -> (TrainState, metrics[T, R])
    update: object  # the single-run gradient step, for tests and benchmarks
    # the XLA options run_chunk is compiled with (settings.scan_compiler_options), as
    # (name, value) pairs: a Trainer stays hashable (run._make_eval caches on it)
    compiler_options: tuple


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


def _make_init(config: Config, env, nets, mesh, num_padded: int):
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

    def init_sharded(keys: jax.Array, hp: RunHyperparams | None = None) -> TrainState:
        hp = run_hyperparams(config) if hp is None else hp
        keys, hp = pad_runs((keys, hp), num_padded)
        shardings = state_shardings(jax.eval_shape(init, keys, hp))
        # Built by jit with the chunk's shardings: every leaf gets its own buffer (the
        # chunk donates its input) and the same placement as the chunk's outputs, so the
        # chunk compiles once.
        return jax.jit(init, out_shardings=shardings)(keys, hp)

    return init_sharded, state_shardings


def _jit_chunk(run_step, chunk_shardings, compiler_options: tuple):
    """run_chunk(state, num_steps) -> (state, metrics [T, R]): the scanned, vmapped steps,
    jitted with the state donated and laid out over the mesh."""

    def scan_body(state: TrainState, _):
        runs, metrics = jax.vmap(run_step, in_axes=(0, None))(state.runs, state.step)
        return TrainState(runs, state.step + 1), metrics

    def run_chunk(state: TrainState, num_steps: int):
        return jax.lax.scan(scan_body, state, None, length=num_steps)

    return jax.jit(
        run_chunk,
        static_argnums=1,
        donate_argnums=0,
        in_shardings=(chunk_shardings[0],),
        out_shardings=chunk_shardings,
        compiler_options=dict(compiler_options),
    )


def _make_train(config: Config, env) -> Trainer:
    env = AutoReset(env if env is not None else envs.make(config.env))
    nets = make_networks(config, env.observation_size, env.action_size)
    update = make_update(nets, config, jax.vmap(env.unwrapped.equilibrium), env.action_size, cert_terms(config, env))
    mesh = runs_mesh(config.num_runs, config.max_devices)
    num_padded = padded_runs(config.num_runs, mesh)
    init_sharded, state_shardings = _make_init(config, env, nets, mesh, num_padded)
    compiler_options = tuple(scan_compiler_options(num_padded // mesh.size, jax.default_backend()).items())
    state_shape = jax.eval_shape(init_sharded, run_keys(config))
    chunk_shardings = (state_shardings(state_shape), NamedSharding(mesh, PartitionSpec(None, "runs")))
    run_step = make_run_step(config, env, nets, update)
    return Trainer(
        config=config,
        env=env,
        nets=nets,
        mesh=mesh,
        num_padded=num_padded,
        init=init_sharded,
        run_chunk=_jit_chunk(run_step, chunk_shardings, compiler_options),
        update=update,
        compiler_options=compiler_options,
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
