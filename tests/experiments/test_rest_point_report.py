"""experiments/rest_point.py's report from rows: its counts follow the rows, not a fixed text."""

import math

import numpy as np

from experiments.rest_point import report, summary_lines


def row(method, seed, basin, witness, settled=True, reason="", rho=0.9, rho_reg=2.0, c_up=1.001, cart=0.1):
    return {"method": method, "seed": seed, "basin": basin, "s_cert": 0.0, "hole_vset": 1.0, "witness_vset": witness,
            "rest_point": [cart, -0.0017, 0.0, 0.0], "settled": settled, "rho": rho, "rho_regulated": rho_reg,
            "reason": reason, "c_rest": 0.0, "hole_rest": 1.0, "s_rest": 0.0 if c_up == c_up else math.nan,
            "c_up_rest": c_up, "s_up_rest": 0.004}


ROWS = [
    row("sac", 0, 0.2, 1.001),
    row("sac", 1, 0.0, 1.5, rho=1.2, c_up=math.nan),  # unstable rest point, witness well above the hole
    row("sac", 2, 0.1, 1.0, settled=False, c_up=math.nan),  # no rest point: settles by chattering
    row("sacla:0.5", 0, 0.0, 1.002, reason="the rest point lies outside D", c_up=math.nan, cart=1.002),
]


def test_summary_counts_follow_the_rows():
    text = "\n".join(summary_lines(ROWS))
    assert "within 1 % of the hole level in 3 of 4 runs (largest ratio 1.500)" in text
    assert "2 of 4 policies come to rest upright inside D, 1 of them linearly stable" in text
    assert "(rho_reg > 1) at 2 of the 2" in text
    assert "1 of the 2 policies with B > 0 have no stable rest point" in text
    assert "c_up/hole 1.0010 to 1.0010, S_up at most 0.4 %" in text


def test_table_marks_rest_points_and_leaves_out_their_numbers_where_there_is_none():
    lines = report(ROWS, "cmd", "hw").splitlines()
    table = {tuple(c.strip() for c in line.strip("|").split("|"))[:2]: line for line in lines if line.startswith("| s")}
    assert "| +0.100 | 0.900 | 2.000 |" in table[("sac", "0")]
    assert "| none | - | - |" in table[("sac", "2")]
    assert "| on the stops | - | - |" in table[("sacla:0.5", "0")]
    assert "Command: `cmd`" in lines and "Hardware: hw" in lines
    assert lines[-1].endswith("(an estimated input too small): none")
    flagged = report([*ROWS, {**ROWS[0], "seed": 9, "above_witness": True}], "cmd", "hw").splitlines()
    assert flagged[-1].endswith("(an estimated input too small): sac seed 9")


def test_the_reference_row_states_its_certified_level_against_the_largest_ellipsoid_in_d():
    lqr = {**row("LQR (reference)", "-", 0.4, math.nan, c_up=14.0), "gain": [[1.0, 2.0, 3.0, 4.0]],
           "c_rest": 8.0, "inside_rest": 8.4, "s_rest": 0.016, "s_up_rest": 0.02, "hole_vset": 2.0,
           "witness_vset": 2.002, "s_up_vset_of_basin": 0.012}
    text = "\n".join(summary_lines([*ROWS, lqr]))
    assert "- LQR (reference): B 40.0 %, c_up/hole 14.000, S_up 2.0 %, S_rest 1.6 %" in text
    assert "certified to c_rest/hole 8.000, the largest ellipsoid inside D at 8.400" in text
    assert "a V_set of its pole block alone: witness/hole 1.001, at most 1.2 % of B below it." in text


def test_a_pole_only_v_set_fails_at_the_hole_exactly_when_the_cart_drives_the_pole():
    """A linear closed loop x' = A x on the pendulum's axes (x, theta, x_dot, theta_dot) whose pole block
    contracts: uncoupled from the cart, the pole's quadratic falls everywhere (no witness); with the cart's
    velocity driving theta_dot, a state just outside the hole with a fast cart raises it."""
    import envs
    from experiments.rest_point import pole_v_set
    from sacla_jax.eval import rest_point as RP

    env = envs.make("pendulum").unwrapped
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (400, 4))
    converged, feasible = np.ones(400, bool), np.ones(400, bool)

    def numbers(coupling):
        a = np.array([[1.0, 0.0, 0.04, 0.0], [0.0, 0.9, 0.0, 0.04], [0.0, 0.0, 0.98, 0.0], [0.0, -0.1, coupling, 0.9]])
        rest = RP.RestPoint(np.zeros(4), True, 0.0, a)
        return pole_v_set(env, lambda x: np.asarray(x) @ a.T, rest, converged, points, feasible, rng, 20000)

    free, driven = numbers(0.0), numbers(0.05)
    assert free["witness_vset"] == math.inf and free["s_up_vset_of_basin"] == 1.0
    assert driven["hole_vset"] == free["hole_vset"] > 0
    assert driven["hole_vset"] < driven["witness_vset"] < 1.05 * driven["hole_vset"]
    assert driven["s_up_vset_of_basin"] < 0.1
