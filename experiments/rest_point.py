"""Where the certificate falls short: the learned V_set, the policy's rest point, and an LQR reference.

    python -m experiments.rest_point RUN_DIR [RUN_DIR ...] --out REPORT.md [--methods sacla:0.5,...]
        [--lqr] [--samples 100000] [--command "..."] [--hardware "..."]

Each RUN_DIR is a trained, exported run directory evaluated with `sacla-jax evaluate --stability`
(roa.json, roa_points.npz). Per run, on the pendulum's closed loop F (the true MJX step):
- the learned V_set: its hole level and the witness level of its certificate search (the lowest V_set at a
  grid centre where dV >= 0): no certificate of that V can reach above the witness;
- the policy's rest point x* (F(x*) = x*), the spectral radius of dF/dx there on all axes and on the
  regulated block alone (> 1: the pole is held up only through the cart, which V_set ignores);
- V_rest = (x - x*)^T P (x - x*) from the discrete Lyapunov equation of A / sqrt(rho(A)) at x*, certified
  in the coordinates where it is |z|^2 (eval/rest_point.py): its certified share S_rest, and c_up / c_hole,
  c_up the lowest V_rest above the hole at a sample of D where a true step does not lower it (an upper bound
  of any certificate of V_rest; at most 1.01 skips the search).
--lqr adds full-state LQRs of the env's linearisation (Q = diag(1 / w^2), w D's half widths, the cart's
entries times 1, 1e-2, 1e-4; R = 1) as references of smooth controllers, with their own basin rollouts, and
for each a V_set of its pole block alone (pole_v_set): its witness bound says whether any V that is zero on
the whole cart cylinder can be certified past the hole for that controller.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
from sacla_jax.eval import basin
from sacla_jax.eval import certificate as CE
from sacla_jax.eval import rest_point as RP
from sacla_jax.rundir.export import load_run_params

FEASIBLE = "feasible"


def _samples(rng, lo, hi, centre, n: int) -> np.ndarray:
    """n uniform points of D and n from a cloud around `centre` (a tenth of D's half widths)."""
    cloud = centre + rng.normal(size=(n, len(lo))) * 0.1 * (hi - lo) / 2
    return np.concatenate([rng.uniform(lo, hi, (n, len(lo))), cloud])


def rest_row(env, policy, policy_params, points, subsets, rng, n_samples: int) -> tuple[dict, RP.RestCertificate]:
    """The rest-point numbers of one closed loop (module docstring), and its certificate."""
    desc = CE.describe(env)
    start = time.perf_counter()
    res = RP.certify_rest_point(env, policy, policy_params, points=points, masks=subsets,
                                witness_sample=lambda lo, hi, centre: _samples(rng, lo, hi, centre, n_samples))
    reg = np.flatnonzero(desc.regulated)
    row = {"rest_point": res.rest.x.tolist(), "settled": res.rest.settled, "rho": res.rest.spectral_radius,
           "rho_regulated": float(np.abs(np.linalg.eigvals(res.rest.jacobian[np.ix_(reg, reg)])).max()),
           "reason": res.reason, "c_rest": res.c_cert, "hole_rest": res.hole_level,
           "s_rest": res.shares.get(FEASIBLE, math.nan), "c_up_rest": math.nan,
           "inside_rest": res.counts.get("level_inside_domain", math.nan)}
    if np.all(np.isfinite(res.p)):
        params = RP.QuadraticParams(jnp.asarray(res.p), jnp.asarray(res.rest.x))
        c_up = res.witness_level
        row["c_up_rest"] = c_up
        row["s_up_rest"] = float((RP.quadratic_values(params, points) < c_up)[subsets[FEASIBLE]].mean())
        # a sound certificate never passes a sampled point where V_rest does not fall: a level above c_up
        # means the estimated Jacobian spread was too small
        row["above_witness"] = bool(res.c_cert > c_up)
    row["seconds"] = time.perf_counter() - start
    return row, res


def run_rows(run_dir: Path, methods: tuple[str, ...], n_samples: int, log) -> list[dict]:
    """One row per run of an evaluated run directory (its learned V_set from roa.json, its policy here,
    from the checkpoints or, where there are none, the export)."""
    config, trainer, all_params, _ = load_run_params(run_dir)
    env, nets, runs = trainer.env.unwrapped, trainer.nets, config.runs()
    roa = json.loads((run_dir / "roa.json").read_text())
    certs = {(c["method"], c["seed"]): c for c in roa.get("certificates", [])}
    with np.load(run_dir / "roa_points.npz") as npz:
        points, converged = npz["points"], npz["basin_converged"]
        subsets = {k[len("subset_"):]: npz[k] for k in npz.files if k.startswith("subset_") and k != "subset_all"}
    rows = []
    for r, meta in enumerate(runs):
        if methods and meta["method"] not in methods:
            continue
        actor = jax.tree_util.tree_map(lambda a, r=r: a[r], all_params.actor)
        cert = certs.get((meta["method"], meta["seed"]), {})
        row = {"method": meta["method"], "seed": meta["seed"], "form": config.nlf_form,
               "basin": float(converged[r][subsets[FEASIBLE]].mean()),
               "s_cert": cert.get("shares", {}).get(FEASIBLE, math.nan),
               "hole_vset": cert.get("hole_level", math.nan),
               "witness_vset": cert.get("counts", {}).get("witness_level", math.nan),
               # the sample of D is the run's own (seeded by its index), whichever runs --methods keeps
               **rest_row(env, CE.ActorPolicy(nets.actor), actor, points, subsets, np.random.default_rng(r),
                          n_samples)[0]}
        log(f"{meta['method']} seed {meta['seed']}: rest {np.round(row['rest_point'], 4).tolist()} "
            f"rho {row['rho']:.3f} (regulated {row['rho_regulated']:.3f}), S_rest {row['s_rest']:.3f}, "
            f"c_up/c_hole {row['c_up_rest'] / row['hole_rest'] if row['hole_rest'] else math.nan:.3f}, "
            f"B {row['basin']:.3f}, {row['seconds']:.0f} s")
        rows.append(row)
    return rows


LQR_CART_WEIGHTS = (1.0, 1e-2, 1e-4)  # --lqr's rows: full-state, then ever gentler on the cart


def pole_v_set(env, step, rest: RP.RestPoint, converged, points, feasible, rng, n: int) -> dict:
    """A V_set for a linear controller: the contracting quadratic of its pole block (theta, theta_dot) at
    x*, zero on the whole cart cylinder like the learned ones. Its hole (the tolerance box, cart free), its
    witness bound from a sample of D (the image checked on the pole's axes only, the cart assumed in D as
    the V_set certificate does) and the share of the basin below that bound: no certificate of it reaches
    more."""
    desc = CE.describe(env)
    lo, hi = CE.domain(desc)
    reg = np.flatnonzero(desc.regulated)
    block = rest.jacobian[np.ix_(reg, reg)]
    if not np.abs(np.linalg.eigvals(block)).max() < 1:
        return {"hole_vset": math.nan, "witness_vset": math.nan, "s_up_vset_of_basin": math.nan}
    p = np.zeros((len(lo), len(lo)))
    p[np.ix_(reg, reg)] = RP.contracting_lyapunov_matrix(block, np.diag(1.0 / (0.5 * (hi - lo)[reg]) ** 2))
    centre = np.where(desc.regulated, rest.x, 0.0)
    params = RP.QuadraticParams(jnp.asarray(p), jnp.asarray(centre))
    hole = RP.rest_hole_level(params, desc)
    samples = _samples(rng, lo, hi, centre, n)  # the cloud about x* on the pole, uniform on the cart
    free = ~desc.regulated
    samples[n:, free] = rng.uniform(lo[free], hi[free], (n, int(free.sum())))
    free_lo, free_hi = np.where(free, -np.inf, lo), np.where(free, np.inf, hi)
    c_up, _ = RP.level_upper_bound(step, lambda x: RP.quadratic_values(params, x), free_lo, free_hi, hole, samples)
    below = (RP.quadratic_values(params, points) < c_up) & converged
    basin_share = converged[feasible].mean()
    return {"hole_vset": hole, "witness_vset": c_up,
            "s_up_vset_of_basin": float(below[feasible].mean() / basin_share) if basin_share > 0 else math.nan}


def lqr_row(env_name: str, n_samples: int, log, cart_weight: float = 1.0) -> dict:
    """A full-state LQR reference (Q = diag(1 / w^2), the cart's entries times cart_weight): its gain, basin
    on the env's basin points, rest-point numbers and the pole-only V_set's witness bound."""
    env = envs.make(env_name)
    desc = CE.describe(env)
    lo, hi = CE.domain(desc)
    a, b = RP.linearise(env)
    weights = np.where(desc.regulated, 1.0, cart_weight)
    k = RP.lqr_gain(a, b, np.diag(weights / (0.5 * (hi - lo)) ** 2), np.eye(b.shape[1]))
    params = RP.linear_policy_params(k)
    ps = basin.basin_points(env)
    points = np.asarray(ps.points)
    subsets = {name: np.asarray(m) for name, m in env.point_subsets(points).items()}
    per_point = basin.rollout_basin(env, basin.start_states(env, points), lambda x: RP.LinearPolicy()(params, x),
                                    lambda x: jnp.zeros(x.shape[0]))
    converged = np.asarray(per_point["converged"])
    label = "LQR (reference)" if cart_weight == 1.0 else f"LQR, cart weight {cart_weight:g}"
    row = {"method": label, "seed": "-", "form": "-", "gain": k.tolist(), "cart_weight": cart_weight,
           "basin": float(converged[subsets[FEASIBLE]].mean()), "s_cert": math.nan}
    numbers, res = rest_row(env, RP.LinearPolicy(), params, points, subsets, np.random.default_rng(0), n_samples)
    row.update(numbers)
    step = CE.closed_loop(env, RP.LinearPolicy(), params, 4096)
    row.update(pole_v_set(env, step, res.rest, converged, points, subsets[FEASIBLE], np.random.default_rng(1),
                          n_samples))
    log(f"{label}: K {np.round(k, 3).tolist()}, B {row['basin']:.3f}, S_rest {row['s_rest']:.3f}, "
        f"c_up/c_hole {row['c_up_rest'] / row['hole_rest']:.3f}, pole V_set witness/hole "
        f"{row['witness_vset'] / row['hole_vset']:.3f}")
    return row


def _pct(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _ratio(num, den) -> str:
    return "n/a" if not (np.isfinite(num) and np.isfinite(den) and den > 0) else f"{num / den:.3f}"


def _upright(row) -> bool:
    """A rest point inside D (not the pole resting on the hinge's stop, nor the cart on the rail's)."""
    return bool(row["settled"]) and row["reason"] != "the rest point lies outside D"


def _rest_cell(row) -> str:
    if not row["settled"]:
        return "none"
    return "on the stops" if not _upright(row) else f"{row['rest_point'][0]:+.3f}"


def summary_lines(rows: list[dict]) -> list[str]:
    learned = [r for r in rows if r["seed"] != "-"]
    lines = []
    if learned:
        w = np.array([r["witness_vset"] / r["hole_vset"] for r in learned])
        upright = [r for r in learned if _upright(r)]
        stable = [r for r in upright if r["rho"] < 1]
        settling = [r for r in learned if r["basin"] > 0]
        c_up = [r["c_up_rest"] / r["hole_rest"] for r in stable]
        s_up = [r.get("s_up_rest", math.nan) for r in stable]
        lines += [
            f"- Learned V_set: the witness lies within 1 % of the hole level in {int((w <= 1.01).sum())} of "
            f"{len(learned)} runs (largest ratio {w.max():.3f}): a true one-step increase of V_set just "
            "outside the hole, so no certificate of these V, however fine or tight, reaches beyond it.",
            f"- Rest points: {len(upright)} of {len(learned)} policies come to rest upright inside D, "
            f"{len(stable)} of them linearly stable; the pole's block (theta, theta_dot) alone is unstable "
            f"(rho_reg > 1) at {sum(r['rho_regulated'] > 1 for r in upright)} of the {len(upright)}: the "
            "pole is held up through the cart, which V_set ignores.",
            f"- {sum(r not in stable for r in settling)} of the {len(settling)} policies with B > 0 have no "
            "stable rest point: they settle into the tolerance box by chattering, not by a contraction.",
        ]
        if stable:
            lines.append(f"- V_rest at the {len(stable)} stable rest points: c_up/hole {min(c_up):.4f} to "
                         f"{max(c_up):.4f}, S_up at most {100 * np.nanmax(s_up):.1f} %: no quadratic about the "
                         "rest point decreases beyond the tolerance box either.")
    for r in rows:
        if r["seed"] == "-":
            ratio = _ratio(r["c_up_rest"], r["hole_rest"])
            pole = _ratio(r.get("witness_vset", math.nan), r.get("hole_vset", math.nan))
            lines.append(f"- {r['method']}: B {_pct(r['basin'])} %, c_up/hole {ratio}, "
                         f"S_up {_pct(r.get('s_up_rest', math.nan))} %, S_rest {_pct(r['s_rest'])} % (gain K "
                         f"{np.round(r['gain'], 3).tolist()}; certified to c_rest/hole "
                         f"{_ratio(r['c_rest'], r['hole_rest'])}, the largest ellipsoid inside D at "
                         f"{_ratio(r.get('inside_rest', math.nan), r['hole_rest'])}); a V_set of its pole block "
                         f"alone: witness/hole {pole}, at most {_pct(r.get('s_up_vset_of_basin', math.nan))} % "
                         "of B below it.")
    return lines


def report(rows: list[dict], command: str, hardware: str) -> str:
    lines = ["# Where the certificate falls short: learned V_set, rest point, LQR reference", "",
             "Per run, on the true MJX closed loop; shares in % of the feasible points (|theta| <= pi/2) of the 71"
             " x 71 slice. witness/hole: the lowest learned V_set at a certificate grid centre where one true step"
             " does not lower it, over its hole level: at <= 1 no certificate of that V reaches beyond the hole "
             "(LQR rows: a V_set of the pole's block alone, the contracting quadratic of its linearisation, "
             "witness from a sample of D). rest point: the cart's place at x* (F(x*) = x*), none when the rollout "
             "from 0 does not come to rest; rho, rho_reg: spectral radius of dF/dx at x*, on all axes and on "
             "(theta, theta_dot) alone. S_rest: the certified share of V_rest, the contracting discrete-Lyapunov "
             "quadratic at x* (certified in the coordinates where it is |z|^2; no search where c_up/hole <= 1.01);"
             " c_up/hole: the witness bound for V_rest from a sample of D, S_up the share below c_up (an upper "
             "bound of S_rest). experiments/rest_point.py says how each is computed.", "",
             f"Command: `{command}`", "", f"Hardware: {hardware}", "", "## Summary", "", *summary_lines(rows), "",
             "## Per run", "",
             "| method | seed | B | S_cert | witness/hole (V_set) | rest point (cart) | rho | rho_reg | S_rest | "
             "c_up/hole (V_rest) | S_up |", "| --- |" + " ---: |" * 10]
    for r in rows:
        at_rest = _upright(r)
        rho = f"{r['rho']:.3f}" if at_rest else "-"
        rho_reg = f"{r['rho_regulated']:.3f}" if at_rest else "-"
        lines.append(f"| {r['method']} | {r['seed']} | {_pct(r['basin'])} | {_pct(r['s_cert'])} | "
                     f"{_ratio(r['witness_vset'], r['hole_vset'])} | {_rest_cell(r)} | {rho} | {rho_reg} | "
                     f"{_pct(r['s_rest'])} | {_ratio(r['c_up_rest'], r['hole_rest'])} | "
                     f"{_pct(r.get('s_up_rest', math.nan))} |")
    above = [f"{r['method']} seed {r['seed']}" for r in rows if r.get("above_witness")]
    lines += ["", "Certified levels above their sampled witness bound (an estimated input too small): "
              + (", ".join(above) if above else "none")]
    return "\n".join(lines + [""])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.rest_point", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", nargs="*", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the report (markdown); a .json of the rows beside it")
    p.add_argument("--methods", default="", help="comma-separated method labels to keep (default: all)")
    p.add_argument("--lqr", action="store_true", help="add the full-state LQR reference of the pendulum")
    p.add_argument("--samples", type=int, default=100_000, help="sample points of D per part (uniform, cloud)")
    p.add_argument("--rows", type=Path, default=None, help="re-render a report from its .json rows (no runs)")
    p.add_argument("--command", default="(not given)")
    p.add_argument("--hardware", default="(not given)")
    args = p.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.rows is not None:
        rows = json.loads(args.rows.read_text())
        args.out.write_text(report(rows, args.command, args.hardware))
        log(f"wrote {args.out}")
        return 0
    rows = [row for d in args.run_dirs for row in run_rows(d, methods, args.samples, log)]
    if args.lqr:
        rows += [lqr_row("pendulum", args.samples, log, w) for w in LQR_CART_WEIGHTS]
    if not rows:
        raise SystemExit("rest_point: no runs (give RUN_DIRs or --lqr)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report(rows, args.command, args.hardware))
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float))
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
