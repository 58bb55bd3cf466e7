"""Small linear algebra without library calls: SPD solves (7 x 7 mass matrix, 4 x 4 Q_uu) and products.

`jnp.linalg.cholesky` and `solve_triangular` call LAPACK once per matrix on
CPU, which costs microseconds of dispatch for a few dozen flops, inside every
step of a scan and every point of a vmap. Unrolled over the entries of a
matrix this small, a factorisation is a few dozen scalar operations that XLA
fuses, and under vmap each one is a single vector operation over the batch.

`stack` materialises such separately computed entries before stacking them:
XLA's CPU backend fuses a concatenate with its operands' producers and
re-emits the producer graph inside each operand's branch, so a stack of the
seven entries of a triangular solve recomputes the factorisation and the
substitutions once per entry (measured 25x slower on 5000 7 x 7 solves).

`matmul` is a small matrix product written the same way, for the backward
pass's scan: with no library call in its body, XLA compiles the whole scan
into one CPU kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def stack(values, axis=0):
    """`jnp.stack(values, axis)` of entries computed apart, each materialised first (module doc)."""
    return jnp.stack(jax.lax.optimization_barrier(list(values)), axis)


def matmul(a, b):
    """a @ b for small matrices (..., i, k) and (..., k, j): a sum of k outer products, materialised.

    XLA's CPU backend sends a dot, or a reduction, to a library (Eigen or
    a YNNPACK fusion), and a `lax.scan` whose body makes a library call runs
    as one thunk per kernel per step. Written as k multiply-adds, the product
    is one loop fusion (vectorised over a leading batch), and a scan of such
    steps compiles into a single kernel (XLA's small-while-loop hoisting).
    The barrier keeps XLA from re-emitting the sum inside each consumer.
    """
    terms = (a[..., :, k, None] * b[..., None, k, :] for k in range(a.shape[-1]))
    return jax.lax.optimization_barrier(sum(terms))


def cholesky_factor(M):
    """Lower Cholesky factor of an SPD (n, n) M, as nested lists of scalars, with 1 / diag.

    Only the lower triangle of M is read. A matrix that is not positive
    definite gives NaN entries (as `jnp.linalg.cholesky` does).

    Returns:
        (L, inverse_diagonal): L[i][j] for j <= i (None above the diagonal).
    """
    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]
    inverse_diagonal = [None] * n
    for j in range(n):
        pivot = M[j, j]
        for k in range(j):
            pivot = pivot - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(pivot)
        inverse_diagonal[j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            entry = M[i, j]
            for k in range(j):
                entry = entry - L[i][k] * L[j][k]
            L[i][j] = entry * inverse_diagonal[j]
    return L, inverse_diagonal


def cholesky_solve(factor, b, materialise=True):
    """Solve L L' x = b for b (n,) or (n, k), by forward and back substitution.

    `materialise` stacks the entries of x with `stack` (module doc); False
    uses a plain `jnp.stack`, which measured faster for the 4 x 4 solves of
    the backward pass, where XLA recomputes little.
    """
    L, inverse_diagonal = factor
    n = len(L)
    y = [None] * n
    for i in range(n):
        value = b[i]
        for k in range(i):
            value = value - L[i][k] * y[k]
        y[i] = value * inverse_diagonal[i]
    x = [None] * n
    for i in reversed(range(n)):
        value = y[i]
        for k in range(i + 1, n):
            value = value - L[k][i] * x[k]
        x[i] = value * inverse_diagonal[i]
    return stack(x) if materialise else jnp.stack(x)


def factor_is_finite(factor):
    """True when every entry of the factor is finite (False for a matrix that is not positive definite)."""
    L, _ = factor
    entries = [v for row in L for v in row if v is not None]
    return jnp.all(jnp.isfinite(jnp.stack(entries)))
