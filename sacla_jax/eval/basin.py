"""The true basin of attraction: closed-loop rollouts in the simulator (pure, jittable, vmappable over runs).

F(x) is one env step from state x under the policy's deterministic action tanh(mean(x));
g(x) = env.equilibrium(x); V_set(x) = V(x, g(x)). From each start x_0 (env.reset_to(point))
F is rolled out 2T steps, x_1 .. x_2T, and per point only running aggregates are kept:

  converged      finite up to T, and x_t inside the env's tolerance box (stability_error
                 <= 1) for every t in (T - K, T]: the empirical basin B
  converged_2t   the same label at 2T (window (2T - K, 2T]): B should not depend on T
  task           finite and no task violation (env.task_violation) at any t <= T
  limit_contact  env.at_limit at some t <= T (pendulum: the cart at its rail stop)
  decrease       V_set(x_{t+1}) < V_set(x_t) for every t < first_entry (every t < T if the
                 path never enters the box by T): D = B & decrease, the paper's "decreasing
                 Lyapunov value along trajectories" made literal
  first_entry    first t <= T with x_t in the box, -1 if none
  last_outside   last t <= T with x_t outside the box (or not finite), -1 if none
  first_violation  first t <= T with a task violation, -1 if none
  max_v          max V_set(x_t) over t <= T (NaN once the path is not finite); v_start = V_set(x_0)
  max_abs        (n, d) max |x_t| per axis over t <= T
  cost           sum over t <= T of stability_error(x_t)^2 (+inf if not finite): the oracle
                 W(x_0) = 1 - exp(-a cost dt) falls along every path by construction, and
                 its sublevel sets are those of cost
  final_error    stability_error(x_T)
  finite         every x_t finite for t <= T; finite_2t the same up to 2T

T = env.basin_horizon, K = env.basin_window unless given. The rollout is one scan of two
halves of T steps (the step compiled once); the halves' ends give the labels at T and 2T.
`basin_core` takes plain batched callables, so it is tested without MJX or Flax;
`rollout_basin` binds it to an env and a policy callable, `make_basin_evaluator` to an env
and a run's Flax networks, `basin_summary` turns the labels into shares per point subset.

Cost (pendulum, 71 x 71 grid, T = 1000, 256-256 actor, 2-core CPU): about 9.5 us of CPU per
rollout step, 95 CPU-s per run; the MJX step is 3/4 of it (7.8 us), the actor 2.2 us, the
NLF 0.6 us. So the points are split over the local devices (one per core, settings.py)
and stepped CHUNK_LANES at a time on each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sacla_jax.core.config import ConfigError
from sacla_jax.core.networks import deterministic_action

# --------------------------------------------------------------------------------------
# Core


class PathAggregates(NamedTuple):
    """Running aggregates of a batch of paths, each (n,), after t steps."""

    finite: jax.Array  # bool
    first_entry: jax.Array  # int32, -1: not yet
    last_outside: jax.Array  # int32, -1: never
    first_violation: jax.Array  # int32, -1: not yet
    limit_contact: jax.Array  # bool
    decrease: jax.Array  # bool
    max_v: jax.Array  # float
    v: jax.Array  # V_set(x_t)
    error: jax.Array  # stability_error(x_t)
    max_abs: jax.Array  # (n, d) max |x_t| per axis (the certificate's audit: D's free box)
    cost: jax.Array  # sum over t of stability_error(x_t)^2 (the oracle W's order; inf once not finite)


def _first(step_index, mask, t):
    """Record t where mask holds and nothing is recorded yet (-1)."""
    return jnp.where((step_index < 0) & mask, t, step_index)


def _cost(error):
    """One step's term of the oracle's cost: error^2, +inf where not finite."""
    return jnp.where(jnp.isfinite(error), jnp.square(error), jnp.inf)


def _start_aggregates(x, v, error, violation, limit) -> PathAggregates:
    inside = error <= 1.0  # NaN: outside
    zero, none = jnp.zeros(error.shape, jnp.int32), jnp.full(error.shape, -1, jnp.int32)
    return PathAggregates(
        finite=jnp.all(jnp.isfinite(x), axis=-1),
        first_entry=jnp.where(inside, zero, none),
        last_outside=jnp.where(inside, none, zero),
        first_violation=jnp.where(violation, zero, none),
        limit_contact=limit,
        decrease=jnp.ones(error.shape, bool),
        max_v=v,
        v=v,
        error=error,
        max_abs=jnp.abs(x),
        cost=_cost(error),
    )


def _advance(agg: PathAggregates, t, x, v, error, violation, limit) -> PathAggregates:
    """The aggregates after step t (x = x_t, v = V_set(x_t), ...)."""
    inside = error <= 1.0
    entered_before = agg.first_entry >= 0  # decrease is only asked of the steps before entry
    return PathAggregates(
        finite=agg.finite & jnp.all(jnp.isfinite(x), axis=-1),
        first_entry=_first(agg.first_entry, inside, t),
        last_outside=jnp.where(inside, agg.last_outside, t),
        first_violation=_first(agg.first_violation, violation, t),
        limit_contact=agg.limit_contact | limit,
        decrease=agg.decrease & (entered_before | (v < agg.v)),  # NaN: not decreasing
        max_v=jnp.maximum(agg.max_v, v),  # NaN propagates
        v=v,
        error=error,
        max_abs=jnp.maximum(agg.max_abs, jnp.abs(x)),  # NaN propagates
        cost=agg.cost + _cost(error),
    )


def basin_core(
    start,
    *,
    step: Callable,
    v_set: Callable,
    stability_error: Callable,
    task_violation: Callable,
    at_limit: Callable,
    horizon: int,
    window: int,
    observe: Callable | None = None,
    chunk_size: int | None = None,
) -> dict:
    """Roll `step` out 2 x horizon steps from `start` and label each path (module docstring).

    start: the batched carry (an (n, d) array, or any pytree, e.g. brax States with a
    leading n axis); step(carry) -> carry, one closed-loop step; observe(carry) -> x (n, d)
    (default: the carry itself); v_set(x) -> (n,); stability_error(x) -> (n,) (<= 1 inside
    the tolerance box); task_violation(x), at_limit(x) -> (n,) bool.
    Returns {name: (n,) array}: bool converged, converged_2t, task, limit_contact, decrease,
    finite, finite_2t; int32 first_entry, last_outside, first_violation; float max_v,
    v_start, final_error, cost; max_abs (n, d). Only the carry and the aggregates live through the scan.
    """
    check_horizon(horizon, window)
    observe = (lambda c: c) if observe is None else observe

    def measure(carry):
        x = observe(carry)
        return x, v_set(x), stability_error(x), task_violation(x), at_limit(x)

    def body(state, _):
        carry, agg, t = state
        carry = step(carry)
        t = t + 1
        return (carry, _advance(agg, t, *measure(carry)), t), None

    def half(state, _):
        state, _ = jax.lax.scan(body, state, None, length=horizon)
        return state, state[1]  # the aggregates at T, then at 2T

    def rollout(start):
        agg0 = _start_aggregates(*measure(start))
        _, ends = jax.lax.scan(half, (start, agg0, jnp.zeros((), jnp.int32)), None, length=2)
        return agg0, *(jax.tree_util.tree_map(lambda a, i=i: a[i], ends) for i in (0, 1))

    agg0, at_t, at_2t = _in_chunks(rollout, start, chunk_size)
    return {
        "converged": at_t.finite & (at_t.last_outside <= horizon - window),
        "converged_2t": at_2t.finite & (at_2t.last_outside <= 2 * horizon - window),
        "task": at_t.finite & (at_t.first_violation < 0),
        "limit_contact": at_t.limit_contact,
        "decrease": at_t.decrease,
        "finite": at_t.finite,
        "finite_2t": at_2t.finite,
        "first_entry": at_t.first_entry,
        "last_outside": at_t.last_outside,
        "first_violation": at_t.first_violation,
        "max_v": at_t.max_v,
        "v_start": agg0.v,
        "final_error": at_t.error,
        "max_abs": at_t.max_abs,
        "cost": at_t.cost,
    }


def _in_chunks(fn, batch, chunk_size: int | None):
    """fn over the leading axis of `batch` in pieces of chunk_size, one after another
    (lax.map), the last padded with copies of the last row; fn's outputs are (n, ...)."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if chunk_size is not None and chunk_size < 1:
        raise ConfigError(f"basin chunk size: need an integer >= 1 or None, got {chunk_size!r}")
    if chunk_size is None or chunk_size >= n:
        return fn(batch)
    num_chunks = -(-n // chunk_size)

    def split(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], num_chunks * chunk_size - n, axis=0)])
        return a.reshape(num_chunks, chunk_size, *a.shape[1:])

    out = jax.lax.map(fn, jax.tree_util.tree_map(split, batch))
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:])[:n], out)


def check_horizon(horizon, window) -> None:
    for name, value in (("horizon", horizon), ("window", window)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ConfigError(f"basin {name}: need an integer >= 1, got {value!r}")
    if window > horizon:
        raise ConfigError(f"basin window: {window} steps do not fit in a horizon of {horizon}")


# --------------------------------------------------------------------------------------
# Binding to an env (a policy callable, or a run's Flax networks)


# Rollouts stepped together on one device (runs x points). The pendulum's closed loop costs
# 14.4 us of CPU per rollout step with all 5,041 grid points in one batch and 10.1-10.6 us
# in chunks of 256-1024 (2-core CPU, 256-256 actor): the chunk's intermediates stay in cache.
CHUNK_LANES = 512
POINTS_AXIS = "points"


def _env(env):
    return getattr(env, "unwrapped", env)


def basin_points(env):
    """The envs.PointSet the rollouts start from (env.basin_point_set of its roa_point_sets)."""
    env = _env(env)
    return env.roa_point_sets()[env.basin_point_set]


def start_states(env, points):
    """env.reset_to of each point (n, d), batched: States with a leading n axis, on one device."""
    return jax.jit(jax.vmap(_env(env).reset_to))(jnp.asarray(points, jnp.float32))


def rollout_basin(env, starts, policy: Callable, v_set: Callable, horizon: int | None = None,
                  window: int | None = None, chunk_size: int | None = None) -> dict:
    """basin_core's dict for the closed loop env.step(state, policy(state.obs)) from `starts`
    (start_states); policy(x) -> actions in [-1, 1] and v_set(x) -> (n,), both batched over
    observations (n, d). horizon, window: the env's basin_horizon, basin_window unless given."""
    env = _env(env)
    horizon = env.basin_horizon if horizon is None else horizon
    window = env.basin_window if window is None else window
    env_step = jax.vmap(env.step)
    return basin_core(
        starts,
        step=lambda states: env_step(states, policy(states.obs)),
        observe=lambda states: states.obs,
        v_set=v_set,
        stability_error=jax.vmap(env.stability_error),
        task_violation=jax.vmap(env.task_violation),
        at_limit=jax.vmap(env.at_limit),
        horizon=horizon,
        window=window,
        chunk_size=chunk_size,
    )


def _run_basin(env, nets, horizon, window, chunk_size):
    """f(params, starts) -> rollout_basin's dict for ONE run's Params (actor, nlf)."""
    goal_fn = jax.vmap(_env(env).equilibrium)

    def evaluate(params, starts):
        def policy(x):
            return deterministic_action(nets.actor.apply(params.actor, x))

        def v_set(x):
            return nets.nlf.apply(params.nlf, x, goal_fn(x))

        return rollout_basin(env, starts, policy, v_set, horizon, window, chunk_size)

    return evaluate


def points_mesh(devices=None) -> Mesh:
    """A 1-D mesh the start points are split over: every local device unless given."""
    return Mesh(np.array(jax.local_devices() if devices is None else list(devices)), (POINTS_AXIS,))


def _on_each_device(fn, mesh, replicated_args: int = 0):
    """shard_map of fn: its first `replicated_args` arguments whole on every device, the
    last split along its leading (points) axis; every output split the same way. The
    rollouts of different points never interact, so no replication check is needed."""
    specs = (PartitionSpec(),) * replicated_args + (PartitionSpec(POINTS_AXIS),)
    return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(POINTS_AXIS), check_vma=False)


def _sharded_starts(env, points, mesh):
    """(start States padded to a multiple of the mesh size and split over it, real count n).
    Computed once: they do not depend on a run's params (Fetch: 200 substeps of settling)."""
    points = jnp.asarray(points, jnp.float32)
    n = points.shape[0]
    padded = jnp.concatenate([points, jnp.repeat(points[-1:], -n % mesh.size, axis=0)])
    padded = jax.device_put(padded, NamedSharding(mesh, PartitionSpec(POINTS_AXIS)))
    return jax.jit(_on_each_device(jax.vmap(env.reset_to), mesh))(padded), n


def _check_sizes(env, horizon, window, chunk_lanes) -> None:
    check_horizon(env.basin_horizon if horizon is None else horizon, env.basin_window if window is None else window)
    if chunk_lanes is not None and (isinstance(chunk_lanes, bool) or not isinstance(chunk_lanes, int | np.integer)
                                    or chunk_lanes < 1):
        raise ConfigError(f"basin chunk_lanes: need an integer >= 1 or None, got {chunk_lanes!r}")


def make_basin_evaluator(env, nets, points, horizon: int | None = None, window: int | None = None,
                         chunk_lanes: int | None = CHUNK_LANES, devices=None):
    """evaluate(params) -> {name: (n,) array} (basin_core's keys) for ONE run's Params
    (actor, nlf), rolled out from env.reset_to(points) (computed here, once). The points are
    split over `devices` (default: every local device), chunk_lanes at a time on each
    (None: all at once). evaluate calls a jitted program with the start states as an
    argument; to evaluate many runs, use make_batched_basin_evaluator."""
    env = _env(env)
    _check_sizes(env, horizon, window, chunk_lanes)
    mesh = points_mesh(devices)
    starts, n = _sharded_starts(env, points, mesh)
    rollouts = _on_each_device(_run_basin(env, nets, horizon, window, chunk_lanes), mesh, replicated_args=1)
    program = jax.jit(lambda params, starts: {k: v[:n] for k, v in rollouts(params, starts).items()})
    everywhere = NamedSharding(mesh, PartitionSpec())
    # params may sit on one device (a run sliced from a sharded state): copy them to each
    return lambda params: program(jax.device_put(params, everywhere), starts)


def make_batched_basin_evaluator(env, nets, points, horizon: int | None = None, window: int | None = None,
                                 chunk_lanes: int | None = CHUNK_LANES, devices=None):
    """f(params_batched) -> {name: (R, n) array}: the evaluator vmapped over the leading runs
    axis of Params, one jitted program per run count R. A chunk steps ceil(chunk_lanes / R)
    points of every run together, so the lanes per step stay about chunk_lanes."""
    env = _env(env)
    _check_sizes(env, horizon, window, chunk_lanes)
    mesh = points_mesh(devices)
    starts, n = _sharded_starts(env, points, mesh)
    everywhere = NamedSharding(mesh, PartitionSpec())
    programs = {}

    def program(num_runs):
        chunk = None if chunk_lanes is None else -(-chunk_lanes // num_runs)
        rollouts = _on_each_device(_run_basin(env, nets, horizon, window, chunk), mesh, replicated_args=1)
        batched = jax.vmap(rollouts, in_axes=(0, None))
        return jax.jit(lambda params, starts: {k: v[:, :n] for k, v in batched(params, starts).items()})

    def evaluate_batched(params):
        num_runs = jax.tree_util.tree_leaves(params)[0].shape[0]
        if num_runs not in programs:
            programs[num_runs] = program(num_runs)
        return programs[num_runs](jax.device_put(params, everywhere), starts)

    return evaluate_batched


# --------------------------------------------------------------------------------------
# Report


def _share(mask, within) -> float:
    """% of the `within` points where mask holds (NaN when there are none)."""
    n = int(np.sum(within))
    return float(100.0 * np.sum(mask & within) / n) if n else float("nan")


def basin_summary(per_point: dict, subsets: dict) -> dict:
    """{subset: {name: value}} of ONE run's per-point labels (n,) (basin_core's dict) on each
    subset mask (n,) (env.point_subsets(points)). Shares in %:

      n                 points in the subset (a count, not a %)
      basin             B: converged at T
      task_basin        paths finite and without a task violation up to T, converged or
                        not (pendulum: |theta_t| <= 0.2 for all t <= T, the episode's success)
      limit_of_basin    % of B whose path touched the limit (NaN for an empty B)
      basin_off_limit   converged without touching the limit
      decrease          D: converged and V_set decreasing until the tolerance box
      decrease_of_basin % of B in D (NaN for an empty B)
      changed_2t        labels that differ between T and 2T
      nonfinite         paths not finite up to T
    """
    host = {k: np.asarray(v) for k, v in per_point.items()}
    basin = host["converged"]
    out = {}
    for name, mask in subsets.items():
        mask = np.asarray(mask, bool)
        out[name] = {
            "n": int(mask.sum()),
            "basin": _share(basin, mask),
            "task_basin": _share(host["task"], mask),
            "limit_of_basin": _share(host["limit_contact"], basin & mask),
            "basin_off_limit": _share(basin & ~host["limit_contact"], mask),
            "decrease": _share(basin & host["decrease"], mask),
            "decrease_of_basin": _share(host["decrease"], basin & mask),
            "changed_2t": _share(basin != host["converged_2t"], mask),
            "nonfinite": _share(~host["finite"], mask),
        }
    return out
