"""Region of attraction (docs/method.md, "Evaluation"): pure, jittable, vmappable over runs.

ROA % (paper eq. 10) = share of test points whose Lie derivative is negative, with the
policy's deterministic action tanh(mean). Three estimators side by side:

  wm_sample  LV(x) = mean_k V(x~'_k, g) - V(x, g), x~'_k ~ f_xi(x, u), K draws (the paper's)
  wm_mean    LV(x) = V(mu_xi(x, u), g) - V(x, g)
  true       LV(x) = V(x1, g0) - V(x0, g0), x0 = env.reset_to(x).obs, x1 = env.step(...).obs

with g = equilibrium(x). For the pendulum x0 == x. For Fetch, reset_to moves the arm to the
grid point and lets it settle; points the arm cannot reach (most of the +-2 box) start
where the arm ends up, so the true estimator is measured from the state the simulator is
really in (`true_start`, and `reach_error` = ||x0 - x|| per point, are returned).

Beyond the paper, the classical estimate: the largest c such that every test point with
V < c decreases strictly, reported as the share of test points with V < c (a volume
fraction of the box, in %). Points at the equilibrium itself (||x - g|| <= eq_tol) cannot
decrease and are left out of the condition. A non-finite LV counts as not decreasing.

The core, `roa_core`, takes plain callables, so it is tested without MJX or Flax;
`make_roa_evaluator` binds it to an env and the Flax networks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from sacla_jax.core import lyapunov
from sacla_jax.core.config import ConfigError
from sacla_jax.core.networks import deterministic_action
from sacla_jax.eval.schema import scalar_keys

ESTIMATORS = ("wm_sample", "wm_mean", "true")
EQ_TOL = 1e-6


# --------------------------------------------------------------------------------------
# Core


def check_estimators(estimators: Sequence[str] | str) -> tuple[str, ...]:
    items = estimators.split(",") if isinstance(estimators, str) else list(estimators)
    items = tuple(dict.fromkeys(s.strip() for s in items if s.strip()))
    if not items:
        raise ConfigError(f"estimators: give at least one of {', '.join(ESTIMATORS)}")
    for name in items:
        if name not in ESTIMATORS:
            raise ConfigError(f"estimators: unknown estimator {name!r}; valid: {', '.join(ESTIMATORS)}")
    return items


def sublevel_share(v, lie, excluded=None):
    """(share in %, level c) of the largest sublevel set {V < c} whose points all decrease.

    c = min V over the points that do not decrease (LV >= 0 or not finite), excluding
    `excluded` ones; c = +inf when every point decreases. The share counts ALL points
    with V < c.
    """
    v = jnp.asarray(v)
    lie = jnp.asarray(lie)
    bad = ~(lie < 0)  # NaN counts as not decreasing
    if excluded is not None:
        bad = bad & ~excluded
    level = jnp.min(jnp.where(bad, v, jnp.inf))
    share = 100.0 * jnp.mean((v < level).astype(jnp.float32))
    return share, level


def roa_share(lie):
    """Paper eq. 10 in %: share of points with LV < 0 (NaN counts as not negative)."""
    return 100.0 * jnp.mean((lie < 0).astype(jnp.float32))


FLAT_V_SPREAD = 1e-3
# |LV| below TINY_LV x median V is rounding-level. Measured: the same Fetch
# checkpoints evaluated by two compilations of the evaluator (another program around the
# same MJX step) gave true LVs that differ by up to 2.7e-7, 1.8e-4 of the runs' median V
# (1.5e-3), and flipped the sign at 12-209 of 4,913 main-box points per run.
TINY_LV = 2e-4
TINY_LV_WARN = 50.0  # % of a point set at which evaluate warns


def flatness(v, lies: dict) -> dict:
    """How much the ROA % can mean on a point set (numpy, one run).

    v_spread = (max V - min V) / median V over the finite points: a V that barely varies
    (the paper's risk is minimised by a constant V = eps) makes every LV a rounding-level
    number, and eq. 10 then counts signs of noise. undecided_<e> = % of points whose LV by
    estimator e is exactly 0 or not finite: eq. 10 counts them as not decreasing.
    tiny_lv_<e> = % of the points with a finite LV whose |LV| is below TINY_LV x median V:
    signs that a recompiled program may flip (see TINY_LV), so a ROA % made mostly of them
    measures rounding, not stability.
    """
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    median = float(np.median(v)) if v.size else float("nan")
    spread = float((v.max() - v.min()) / median) if v.size and median > 0 else float("nan")
    out = {"v_spread": spread}
    for name, lie in lies.items():
        lie = np.asarray(lie, np.float64)
        out[f"undecided_{name}"] = float(100.0 * np.mean(~np.isfinite(lie) | (lie == 0)))
        finite = lie[np.isfinite(lie)]
        tiny = np.abs(finite) < TINY_LV * abs(median) if finite.size and np.isfinite(median) else None
        out[f"tiny_lv_{name}"] = float(100.0 * np.mean(tiny)) if tiny is not None else float("nan")
    return out


REACH_TOL = 0.05  # m: a Fetch test point counts as reached when the arm settles this close


def reach_summary(reach_error, tol: float = REACH_TOL) -> dict:
    """Where the true estimator really starts (numpy, one run; reach_error = ||x0 - x||).

    reach_error_median / reach_error_max over the points the simulator could set up;
    unreached = % of points whose settled start is more than `tol` from the requested one
    (the true LV is then measured at another state than the WM estimators'); setup_failed =
    % of points whose start state is not finite (the settle simulation diverged).
    """
    err = np.asarray(reach_error, np.float64)
    finite = np.isfinite(err)
    ok = err[finite]
    return {
        "reach_error_median": float(np.median(ok)) if ok.size else float("nan"),
        "reach_error_max": float(ok.max()) if ok.size else float("nan"),
        "unreached": float(100.0 * np.mean(~finite | (err > tol))),
        "setup_failed": float(100.0 * np.mean(~finite)),
    }


def _true_lie(out: dict, x, u, v_fn, goal_fn, true_step, true_transition):
    """The simulator's one-step LV, from the state it actually starts in (Fetch cannot
    always be set to the point); its start, next state and reach error go into `out`."""
    if true_transition is None:
        if true_step is None:
            raise ValueError("roa_core: the true estimator needs true_step or true_transition")
        x0, x1 = x, true_step(x, u)
    else:
        x0, x1 = true_transition(x)
    g0 = goal_fn(x0)
    v0 = v_fn(x0, g0)
    out.update(true_start=x0, true_next=x1, reach_error=jnp.linalg.norm(x0 - x, axis=-1), v_true_start=v0)
    return v_fn(x1, g0) - v0


def roa_core(
    points,
    key,
    *,
    policy: Callable,
    v_fn: Callable,
    goal_fn: Callable,
    wm: Callable | None = None,
    true_step: Callable | None = None,
    true_transition: Callable | None = None,
    estimators: Sequence[str] = ESTIMATORS,
    num_samples: int = 4,
    eq_tol: float = EQ_TOL,
) -> dict:
    """Evaluate the ROA at `points` (n, d) with batched callables.

    policy(x) -> u; v_fn(x, g) -> V (n,); goal_fn(x) -> g; wm(x, u) -> (mean, log_std);
    true_step(x, u) -> x' (start = the point itself) or true_transition(x) -> (x0, x1)
    (the simulator's actual start state and its next state under the policy).

    Returns, per estimator e: roa_e (%), sublevel_e (%), level_e, lie_e (n,); and
    v (n,), action (n, a), plus wm_mean / wm_std (n, d) when a WM estimator runs and
    true_start / true_next / reach_error when "true" runs.
    """
    estimators = check_estimators(estimators)
    x = jnp.asarray(points)
    g = goal_fn(x)
    u = policy(x)
    v = v_fn(x, g)
    excluded = jnp.linalg.norm(x - g, axis=-1) <= eq_tol
    out = {"v": v, "action": u}
    if {"wm_sample", "wm_mean"} & set(estimators):
        if wm is None:
            raise ValueError("roa_core: the WM estimators need wm(x, u)")
        mean, log_std = wm(x, u)
        out["wm_mean"], out["wm_std"] = mean, jnp.exp(log_std)
    lies = {}
    if "wm_sample" in estimators:
        draws = lyapunov.sample_next_states(mean, log_std, key, num_samples, "sample")
        lies["wm_sample"] = lyapunov.lie_derivative(v_fn, x, g, draws)
    if "wm_mean" in estimators:
        lies["wm_mean"] = v_fn(mean, g) - v
    if "true" in estimators:
        lies["true"] = _true_lie(out, x, u, v_fn, goal_fn, true_step, true_transition)
    for name in estimators:
        lie = lies[name]
        out[f"lie_{name}"] = lie
        out[f"roa_{name}"] = roa_share(lie)
        if name == "true":  # measured from where the simulator really starts (Fetch: settled)
            x0 = out["true_start"]
            v_here, excluded_here = out["v_true_start"], jnp.linalg.norm(x0 - goal_fn(x0), axis=-1) <= eq_tol
        else:
            v_here, excluded_here = v, excluded
        out[f"sublevel_{name}"], out[f"level_{name}"] = sublevel_share(v_here, lie, excluded_here)
    return out


# --------------------------------------------------------------------------------------
# Test points: each env owns its grids (env.roa_point_sets); checked here first, so a bad
# flag is a ConfigError naming it.


def _check_grid(box, points_per_axis) -> None:
    if points_per_axis is not None:
        if isinstance(points_per_axis, bool) or not isinstance(points_per_axis, int | np.integer):
            raise ConfigError(f"points: points per axis must be an integer, got {points_per_axis!r}")
        if points_per_axis < 2:
            raise ConfigError(f"points: need at least 2 points per axis, got {points_per_axis}")
    if box is not None:
        if isinstance(box, bool) or not isinstance(box, int | float | np.floating | np.integer):
            raise ConfigError(f"box: half width must be a number, got {box!r}")
        if not math.isfinite(box) or box <= 0:
            raise ConfigError(f"box: half width must be a positive finite number, got {box}")


def point_sets(env, box: float | None = None, points_per_axis: int | None = None) -> dict:
    """{name: envs.PointSet}: the env's ROA test points ("main", and for Fetch, unless a box
    is given, "goalbox"), with the box half width and points per axis given or the env's."""
    _check_grid(box, points_per_axis)
    return _env(env).roa_point_sets(box, points_per_axis)


def figure_point_sets(env, box: float | None = None) -> dict:
    """{name: envs.PointSet} evaluated for the figures only (Fetch's action arrows)."""
    _check_grid(box, None)
    return _env(env).figure_point_sets(box)


# --------------------------------------------------------------------------------------
# Binding to an env and the Flax networks


def _env(env_name_or_env):
    if isinstance(env_name_or_env, str):
        return envs.make(env_name_or_env)
    return getattr(env_name_or_env, "unwrapped", env_name_or_env)


def bind(env, nets, params):
    """Batched callables (policy, v_fn, goal_fn, wm, true_transition) of one run's params."""
    goal_fn = jax.vmap(env.equilibrium)

    def policy(x):
        return deterministic_action(nets.actor.apply(params.actor, x))

    def v_fn(x, g):
        return nets.nlf.apply(params.nlf, x, g)

    def wm(x, u):
        return nets.wm.apply(params.wm, x, u)

    def true_transition(x):
        start = jax.vmap(env.reset_to)(x)
        x0 = start.obs
        nxt = jax.vmap(env.step)(start, policy(x0))
        return x0, nxt.obs

    return policy, v_fn, goal_fn, wm, true_transition


def make_roa_evaluator(
    env_name_or_env,
    nets,
    points,
    estimators: Sequence[str] = ESTIMATORS,
    num_samples: int = 4,
    eq_tol: float = EQ_TOL,
):
    """evaluate(params, key) -> roa_core's dict for ONE run's Params (pure; jit / vmap it)."""
    env = _env(env_name_or_env)
    estimators = check_estimators(estimators)
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ConfigError(f"samples: need an integer >= 1, got {num_samples!r}")
    points = jnp.asarray(points, jnp.float32)
    # The simulator's start states (env.reset_to(point)) do not depend on a run's params:
    # computed once here, not once per run inside the vmap (for Fetch each is 200 substeps
    # of settling, the bulk of the true estimator's cost).
    starts = jax.jit(jax.vmap(env.reset_to))(points) if "true" in estimators else None

    def evaluate(params, key):
        policy, v_fn, goal_fn, wm, _ = bind(env, nets, params)

        def true_transition(x):
            return starts.obs, jax.vmap(env.step)(starts, policy(starts.obs)).obs

        return roa_core(
            points,
            key,
            policy=policy,
            v_fn=v_fn,
            goal_fn=goal_fn,
            wm=wm,
            true_transition=true_transition,
            estimators=estimators,
            num_samples=num_samples,
            eq_tol=eq_tol,
        )

    return evaluate


def run_eval_keys(key, seeds: Sequence[int], num_runs: int) -> jax.Array:
    """One evaluation key per run, from `key` and the run's seed alone, so a run's WM draws
    do not depend on the runs evaluated beside it: a grid split over programs (`sacla-jax
    merge`) gets the numbers of the one program, and the methods of a seed share their
    draws. Runs beyond len(seeds) (the mesh's padding) repeat the last seed; their results
    are never written."""
    seeds = list(seeds) + [seeds[-1]] * (num_runs - len(seeds))
    return jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.asarray(seeds, jnp.uint32))


def make_batched_evaluator(env_name_or_env, nets, points, scalars_only=False, **kwargs):
    """jit(f(params_batched, keys)): the evaluator vmapped over the leading runs axis, one
    key per run (`run_eval_keys`)."""
    evaluate = make_roa_evaluator(env_name_or_env, nets, points, **kwargs)

    def batched(params, keys):
        out = jax.vmap(evaluate)(params, keys)
        if scalars_only:
            out = {k: out[k] for k in scalar_keys(out) if not k.startswith("level_")}
        return out

    return jax.jit(batched)


def make_training_eval(config, env, nets, estimators: Sequence[str] = ESTIMATORS, num_samples=None):
    """f(params_batched, key) -> {name: (R,) array}, for the in-training ROA evaluation.

    Keys: roa_wm_sample, roa_wm_mean, roa_true, sublevel_wm_sample, sublevel_wm_mean,
    sublevel_true (all in %), on the env's default point sets, a set other than "main"
    with its name as a suffix (Fetch: _goalbox). K = config.lie_samples unless given.
    Jitted once; call it between chunks with state.runs.learner.params. Point set i of run
    r draws from fold_in(fold_in(key, i), seed of r), as `sacla-jax evaluate` does.
    """
    env = _env(env)
    num_samples = config.lie_samples if num_samples is None else num_samples
    sets = point_sets(env)
    fns = {
        ps.suffix: make_batched_evaluator(
            env, nets, ps.points, scalars_only=True, estimators=estimators, num_samples=num_samples
        )
        for ps in sets.values()
    }

    seeds = [row["seed"] for row in config.runs()]

    def training_eval(params_batched, key):
        num_runs = jax.tree_util.tree_leaves(params_batched)[0].shape[0]
        out = {}
        for i, (suffix, fn) in enumerate(fns.items()):
            res = fn(params_batched, run_eval_keys(jax.random.fold_in(key, i), seeds, num_runs))
            out.update({f"{k}{suffix}": val for k, val in res.items()})
        return out

    return training_eval


# --------------------------------------------------------------------------------------
# Lyapunov value surface M over one episode (paper section "Visualizing Lyapunov Value
# Evolution", eq. pdf)


def make_value_surface(env_name_or_env, nets, num_samples: int = 100, steps: int = 50):
    """surface(params, key) -> dict over one episode of `steps` steps from env.reset(key):

    v_samples (T, N) = V(x~'_i, g_t) for N WM draws x~'_i ~ f_xi(x_t, u_t), log_density
    (T, N) = log P(x~'_i | mu_t, sigma_t) (product of the per-dimension normals),
    v_true (T,) = V(x_{t+1}, g_t) along the true trajectory, log_density_true (T,) its WM
    log density, v_wm_mean (T,), alive (T,)
    (1 until the episode ends; the sim keeps stepping after, those steps are masked).
    """
    env = _env(env_name_or_env)

    def surface(params, key):
        policy, v_fn, goal_fn, wm, _ = bind(env, nets, params)
        k_reset, k_draw = jax.random.split(key)
        state = env.reset(k_reset)

        def body(carry, k):
            s, alive = carry
            x = s.obs[None]
            u = policy(x)
            g = goal_fn(x)
            mean, log_std = wm(x, u)
            std = jnp.exp(log_std)
            draws = mean + std * jax.random.normal(k, (num_samples, mean.shape[-1]))
            v_samples = v_fn(draws, jnp.broadcast_to(g, draws.shape))
            def log_p(y):
                z = (y - mean) / std
                return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)

            log_density = log_p(draws)
            nxt = env.step(s, u[0])
            v_true = v_fn(nxt.obs[None], g)[0]
            out = {
                "v_samples": v_samples,
                "log_density": log_density,
                "v_true": v_true,
                "log_density_true": log_p(nxt.obs[None])[0],
                "v_wm_mean": v_fn(mean, g)[0],
                "v_start": v_fn(x, g)[0],
                "alive": alive,
            }
            alive = alive * (1.0 - nxt.done)
            return (nxt, alive), out

        keys = jax.random.split(k_draw, steps)
        _, out = jax.lax.scan(body, (state, jnp.ones((), jnp.float32)), keys)
        return out

    return surface
