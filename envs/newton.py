"""A dense, loop-free Newton solver for MuJoCo's constraint problem (shared by both envs).

MJX's solver is a `while_loop` over a ~40-field context whose line search is a scan of
`lax.cond`s. On a GPU every loop test and every cond is a device-to-host copy, and the
pendulum runs the solver 8 times per env step (2 substeps x 4 RK4 stages), so the syncs,
not the arithmetic, set the env step's time. Here the iteration counts are fixed and the
loops are Python loops, unrolled at trace time: one straight-line program.

The linear solves (`spd_solve`) are ours too, unrolled for the models' few dofs, not
jax.scipy's LAPACK calls. On the CPU, jaxlib's batched Cholesky hands a large batch to
XLA's thread pool and blocks its own thread until done; two such calls that XLA runs at
once (the pendulum's next RK4 stage factors its mass matrix while this one solves) take
both threads of a 2-core pool and deadlock, every thread idle. That hung the ROA true
estimator from about 1,800 Fetch states and about 100k pendulum states.
"""

import jax.numpy as jnp


def spd_solve(a, b):
    """x with a x = b for a small symmetric positive definite `a` [n, n] (n static), by an
    unrolled Cholesky factorisation and two triangular solves: elementwise ops only."""
    n = a.shape[-1]
    cols = []  # columns of the lower factor L
    for j in range(n):
        s = a[:, j]
        for k in range(j):
            s = s - cols[k] * cols[k][j]
        cols.append(jnp.where(jnp.arange(n) >= j, s / jnp.sqrt(s[j]), 0.0))
    L = jnp.stack(cols, axis=1)
    y = []  # L y = b
    for i in range(n):
        y.append((b[i] - sum(L[i, k] * y[k] for k in range(i))) / L[i, i])
    x = [None] * n  # L' x = y
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k, i] * x[k] for k in range(i + 1, n))) / L[i, i]
    return jnp.stack(x)


def newton(M, qfrc_smooth, qacc_smooth, J, D, aref, ne, qacc_warm, iterations, ls_steps):
    """C MuJoCo's Newton solver (pyramidal cones, no friction loss), dense and unrolled.

    Minimises 0.5 (a - a0)' M (a - a0) + 0.5 sum_i D_i (J_i a - aref_i)^2 over the active
    rows (equality rows always; limit and contact rows while J_i a - aref_i < 0), starting
    from the cheaper of the warm start and a0 as C and MJX do. Each iteration takes the
    Newton step of the current active set and an exact line search on the piecewise
    quadratic (`ls_steps` 1-D Newton steps; the best of the candidates is kept). No
    while loops: MJX's solver is a while loop over a ~40-field context, which on this CPU
    costs ~200 us per substep at batch 1 (85% of the substep)."""
    eq = jnp.arange(J.shape[0]) < ne

    def parts(qacc):
        jar = J @ qacc - aref
        act = eq | (jar < 0)
        return jar, act

    def cost(qacc):
        jar, act = parts(qacc)
        return (0.5 * (M @ qacc - qfrc_smooth) @ (qacc - qacc_smooth)
                + 0.5 * jnp.sum(D * jar * jar * act))

    qacc = jnp.where(cost(qacc_warm) < cost(qacc_smooth), qacc_warm, qacc_smooth)
    for _ in range(iterations):
        jar, act = parts(qacc)
        ma = M @ qacc
        grad = ma - qfrc_smooth + J.T @ (D * jar * act)
        h = M + J.T @ ((D * act)[:, None] * J)
        p = -spd_solve(h, grad)
        jv, g1, g2 = J @ p, p @ (ma - qfrc_smooth), p @ (M @ p)
        c0 = 0.5 * (ma - qfrc_smooth) @ (qacc - qacc_smooth)

        def line(alpha, jar=jar, jv=jv, c0=c0, g1=g1, g2=g2):
            j = jar + alpha * jv
            a = eq | (j < 0)
            f = c0 + alpha * g1 + 0.5 * alpha * alpha * g2 + 0.5 * jnp.sum(D * j * j * a)
            return f, g1 + alpha * g2 + jnp.sum(a * D * j * jv), g2 + jnp.sum(a * D * jv * jv)

        best_a, best_f = jnp.zeros(()), line(0.0)[0]
        alpha = jnp.ones(())
        for _ in range(ls_steps):
            f, d1, d2 = line(alpha)
            better = f < best_f
            best_a, best_f = jnp.where(better, alpha, best_a), jnp.where(better, f, best_f)
            alpha = alpha - d1 / jnp.maximum(d2, 1e-12)
        f = line(alpha)[0]
        best_a = jnp.where(f < best_f, alpha, best_a)
        qacc = qacc + best_a * p
    jar, act = parts(qacc)
    return qacc, J.T @ (-D * jar * act)
