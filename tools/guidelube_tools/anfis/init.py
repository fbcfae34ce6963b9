"""Initial models: MATLAB genfis1's grid partition, or fuzzy c-means clusters.

Grid: every input's range split into m evenly spaced MFs, every combination a rule (last
input fastest, as genfis1 and the FIS file's grid form). FCM (scikit-fuzzy's cmeans
algorithm, batched over the CV folds here; the tests hold it to scikit-fuzzy): one
rule per cluster with a Gaussian MF per input at the cluster centre, its width the
membership-weighted spread of the cluster; rules grow with clusters, not as a product over
inputs, which is what makes it the choice for more inputs or more data.
"""

from __future__ import annotations

import numpy as np

from guidelube_tools.anfis.mfs import MIN_WIDTH, FloatArray, grid_params
from guidelube_tools.anfis.network import Anfis, grid_rules

# FCM on a million rows would hold (clusters x N) memberships several times over; the
# cluster centres of a uniform subsample are as good for initialisation.
FCM_MAX_ROWS = 20_000


def training_range(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    lo = x.min(axis=0).astype(np.float64)
    span = (x.max(axis=0) - lo).astype(np.float64)
    return lo, span


def genfis_grid(x: FloatArray, mf_counts: list[int], mf_type: str, order: int) -> Anfis:
    if len(mf_counts) != x.shape[1]:
        raise ValueError(f"{len(mf_counts)} MF counts for {x.shape[1]} inputs")
    lo, span = training_range(x)
    return Anfis(
        mf_type=mf_type,
        premise=[grid_params(mf_type, m) for m in mf_counts],
        rules=grid_rules(mf_counts),
        order=order,
        lo=lo,
        span=span,
    )


FCM_FUZZINESS = 2.0
FCM_ERROR = 1e-6
FCM_MAXITER = 500


def fuzzy_cmeans(samples: list[FloatArray], clusters: int, seed: int) -> list[FloatArray]:
    """Fuzzy c-means (Bezdek; the algorithm and seeded start of scikit-fuzzy's `cmeans`,
    which the tests use as the oracle) on several data sets at once: the CV folds' training
    rows, padded to one array, each stopping on its own (a stopped one leaves the batch, so
    the slowest fold does not keep the others' arithmetic going). Returns the memberships
    (C, n_f)."""
    eps = np.finfo(np.float64).eps
    m = FCM_FUZZINESS
    n_max = max(z.shape[0] for z in samples)
    f_count = len(samples)
    data = np.zeros((f_count, n_max, samples[0].shape[1]))
    live = np.zeros((f_count, 1, n_max))
    u = np.zeros((f_count, clusters, n_max))
    for f, z in enumerate(samples):
        data[f, : z.shape[0]] = z
        live[f, 0, : z.shape[0]] = 1.0
        u0 = np.random.RandomState(seed).rand(clusters, z.shape[0])
        u[f, :, : z.shape[0]] = np.fmax(u0 / u0.sum(axis=0, keepdims=True), eps)
    done = np.empty_like(u)
    run = np.arange(f_count)  # the folds still iterating; the arrays below hold only them
    x, lv, cur = data, live, u
    xt = np.ascontiguousarray(data.transpose(0, 2, 1))  # (F, d, N): one input's row at a time
    tol2 = FCM_ERROR * FCM_ERROR
    for _ in range(FCM_MAXITER):
        prev = cur
        un = prev / np.where(lv > 0, prev.sum(axis=1, keepdims=True), 1.0)
        um = (un * un if m == 2.0 else np.fmax(un, eps) ** m) * lv
        centres = um @ x / um.sum(axis=2, keepdims=True)
        # squared distances (F, C, N), summed an input at a time (a 4-d broadcast was the
        # slowest line of the loop)
        d2 = (centres[:, :, 0, None] - xt[:, None, 0, :]) ** 2
        for j in range(1, xt.shape[1]):
            d2 += (centres[:, :, j, None] - xt[:, None, j, :]) ** 2
        if m == 2.0:
            # u_ij = d_ij^-2 / sum_k d_kj^-2 (d at least eps, as below: no overflow)
            t = 1.0 / np.fmax(d2, eps * eps)
        else:
            # u_ij = d_ij^(-2/(m-1)) / sum_k d_kj^(-2/(m-1)), scaled by the column's largest
            # distance first so that the power cannot overflow
            d = np.fmax(np.sqrt(d2), eps)
            t = np.fmax(d / d.max(axis=1, keepdims=True), eps) ** (-2.0 / (m - 1.0))
        cur = t / t.sum(axis=1, keepdims=True) * lv
        going = ((cur - prev) ** 2).sum(axis=(1, 2)) >= tol2
        if not going.all():
            stopped = ~going
            done[run[stopped]] = cur[stopped]
            run, x, xt, lv, cur = run[going], x[going], xt[going], lv[going], cur[going]
            if run.size == 0:
                break
    else:
        done[run] = cur
    return [done[f, :, : z.shape[0]] for f, z in enumerate(samples)]


def genfis_fcm(x: FloatArray, clusters: int, order: int, seed: int) -> Anfis:
    return genfis_fcm_batch([x], clusters, order, seed)[0]


def genfis_fcm_batch(xs: list[FloatArray], clusters: int, order: int, seed: int) -> list[Anfis]:
    """One FCM initial model per data set (the CV folds' training rows), clustered at once."""
    prepared = []
    for x in xs:
        lo, span = training_range(x)
        z = (x - lo) / span
        if z.shape[0] > FCM_MAX_ROWS:
            pick = np.random.default_rng(seed).choice(z.shape[0], FCM_MAX_ROWS, replace=False)
            z = z[np.sort(pick)]
        if clusters < 2 or clusters > z.shape[0]:
            raise ValueError(f"fuzzy c-means needs 2 <= clusters <= rows, got {clusters}")
        prepared.append((lo, span, z))
    memberships = fuzzy_cmeans([z for _, _, z in prepared], clusters, seed)
    out = []
    for (lo, span, z), u in zip(prepared, memberships, strict=True):
        um = u**FCM_FUZZINESS  # (clusters, N)
        centres = um @ z / um.sum(axis=1, keepdims=True)
        premise = []
        for i in range(z.shape[1]):
            d2 = (z[None, :, i] - centres[:, i : i + 1]) ** 2
            sigma = np.sqrt((um * d2).sum(axis=1) / um.sum(axis=1))
            premise.append(np.column_stack([np.maximum(sigma, 10 * MIN_WIDTH), centres[:, i]]))
        rules = np.repeat(np.arange(clusters, dtype=np.int64)[:, None], z.shape[1], axis=1)
        out.append(Anfis(mf_type="gaussmf", premise=premise, rules=rules, order=order, lo=lo,
                         span=span))
    return out
