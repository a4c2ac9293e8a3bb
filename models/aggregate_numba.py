"""CPU kernels of `models.aggregate`, compiled with numba: cover, k-means assignments, moments.

They compute what the torch functions in `models.aggregate` compute (the tests hold the two
equal), one example at a time on numpy arrays, without the `[N, N]` neighbour matrix: modes
sorted along their widest scaled coordinate are tested only against those within 1 on that
coordinate (a pair further apart on one coordinate is further apart overall; the second widest
coordinate rejects most of the rest before the whole distance is taken), and the neighbour lists
found so (CSR) drive the greedy's score updates. For an ensemble whose modes spread over many
thresholds that is a small share of the N^2 pairs (20 x 64 modes in `bench_aggregate`: 53k
window pairs, 14k neighbours, of 819k); for modes all within one threshold it degrades to all
pairs, as the matrix would. k-means stops early once an assignment repeats (all later ones would
be the same). Every distance is summed over the coordinates in order, in float64, as in torch.

The kernels release the GIL; `cover_and_assign` and `moments` split a batch over threads (plain
Python threads, not numba's parallel layer, which aborts the process when two threads enter it).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from itertools import pairwise

import numba
import numpy as np


def cover_and_assign(
    w: np.ndarray, mass: np.ndarray, x: np.ndarray, cols: np.ndarray, scale: np.ndarray,
    picks: np.ndarray, hist: np.ndarray, threads: int,
) -> None:  # fmt: skip
    """Greedy cover and k-means assignments, in place, for a batch.

    Args:
        w: Mode weights `[B, N]` float64.
        mass: The same weights as integer quanta `[B, N]` int64 (the greedy's exact scores).
        x: Mode means `[B, N, D]`; the points (neighbours within distance 1) are the float64
            `x[..., cols] * scale`, `[B, N, F]`.
        cols: Columns of `x` at the horizons `[F]` int64.
        scale: Their scales `[F]` float64.
        picks: Output `[B, M]` int64: the cover's picks, in pick order.
        hist: Output `[B, A, N]` int64: assignment k of each mode to its nearest centre, the
            centres starting at the picks and moved to their members' weighted mean between
            assignments.
        threads: Threads to split the batch over.
    """
    _threaded(
        lambda w, mass, x, picks, hist: _cover_assign_batch(w, mass, x, cols, scale, picks, hist),
        threads, w, mass, x, picks, hist,
    )  # fmt: skip


def moments(
    w: np.ndarray, x: np.ndarray, std: np.ndarray, hist: np.ndarray, total: bool,
    mass: np.ndarray, mu: np.ndarray, var_out: np.ndarray, last: np.ndarray, threads: int,
) -> None:  # fmt: skip
    """Each centre's members' weighted moments, in place, for a batch.

    A centre's members are the modes assigned to it by the last assignment that gave it mass
    (`last`, -1 if none did: then `mu` and `var_out` are left unset for the caller to fill).

    Args:
        w: Mode weights `[B, N]` float64.
        x: Mode means `[B, N, D]` (float32 or float64).
        std: Mode stds `[B, N, D]`, the same dtype.
        hist: Assignments `[B, A, N]` int64 from `cover_and_assign`.
        total: Add the spread of the members' means around the centre to the variance.
        mass: Output `[B, M]` float64: each centre's mass under the final assignment.
        mu: Output `[B, M, D]` float64: the members' weighted mean.
        var_out: Output `[B, M, D]` float64: the members' weighted mean variance (+ spread).
        last: Output `[B, M]` int64: the assignment the members come from, or -1.
        threads: Threads to split the batch over.
    """
    _threaded(
        lambda *a: _moments_batch(*a[:4], total, *a[4:]),
        threads, w, x, std, hist, mass, mu, var_out, last,
    )  # fmt: skip


def _threaded(kernel, threads: int, *arrays: np.ndarray) -> None:
    """Runs `kernel(*arrays)` on contiguous slices of the batch (dim 0), one per thread."""
    b = arrays[0].shape[0]
    threads = max(1, min(threads, b))
    if threads == 1:
        kernel(*arrays)
        return
    bounds = np.linspace(0, b, threads + 1).round().astype(int)
    with ThreadPoolExecutor(threads) as pool:
        jobs = [pool.submit(kernel, *(a[lo:hi] for a in arrays)) for lo, hi in pairwise(bounds)]
        for job in jobs:
            job.result()  # re-raises a kernel's error


@numba.njit(cache=True, nogil=True)
def _cover_assign_batch(w, mass, x, cols, scale, picks, hist):
    points = np.empty((x.shape[1], len(cols)))
    for e in range(w.shape[0]):
        for j in range(x.shape[1]):
            for d in range(len(cols)):
                points[j, d] = np.float64(x[e, j, cols[d]]) * scale[d]
        start, nbr = _neighbours(points)
        _cover(w[e], mass[e], points, start, nbr, picks[e])
        _assign(w[e], points, picks[e], hist[e])


@numba.njit(cache=True, nogil=True)
def _neighbours(pts):
    """CSR neighbour lists `(start [N + 1], nbr)` of points `[N, F]`: j is in i's list when
    |p_i - p_j|^2 <= 1, i itself included."""
    n, f = pts.shape
    spread = np.empty(f)
    for d in range(f):
        spread[d] = pts[:, d].max() - pts[:, d].min()
    by_spread = np.argsort(spread)
    axis, other = by_spread[-1], by_spread[max(f - 2, 0)]
    order = np.argsort(pts[:, axis])
    ordered = np.empty((n, f))  # the points in sweep order, contiguous
    for a in range(n):
        ordered[a] = pts[order[a]]
    # Pairs within 1 on the sort axis (a window of the sorted modes) bound the pairs within 1.
    cap, stop = 0, 0
    for a in range(n):
        stop = max(stop, a + 1)
        while stop < n and ordered[stop, axis] - ordered[a, axis] <= 1.0:
            stop += 1
        cap += stop - a - 1
    first = np.empty(cap, np.int64)
    second = np.empty(cap, np.int64)
    count = np.ones(n, np.int64)  # itself
    pairs = 0
    for a in range(n):
        for b in range(a + 1, n):
            if ordered[b, axis] - ordered[a, axis] > 1.0:
                break
            if abs(ordered[b, other] - ordered[a, other]) > 1.0:
                continue  # so is the whole distance
            d2 = 0.0
            for d in range(f):
                t = ordered[a, d] - ordered[b, d]
                d2 += t * t
            if d2 <= 1.0:
                i, j = order[a], order[b]
                first[pairs], second[pairs] = i, j
                pairs += 1
                count[i] += 1
                count[j] += 1
    start = np.zeros(n + 1, np.int64)
    start[1:] = np.cumsum(count)
    nbr = np.empty(start[n], np.int64)
    fill = start[:n].copy()
    for i in range(n):
        nbr[fill[i]] = i
        fill[i] += 1
    for p in range(pairs):
        i, j = first[p], second[p]
        nbr[fill[i]] = j
        fill[i] += 1
        nbr[fill[j]] = i
        fill[j] += 1
    return start, nbr


@numba.njit(cache=True, nogil=True)
def _cover(w, mass, pts, start, nbr, picks):
    """The greedy of `models.aggregate._greedy_cover`, with the score updates on the lists."""
    n, f = pts.shape
    score = np.zeros(n, np.int64)  # uncovered mass each pick would cover
    for i in range(n):
        for c in range(start[i], start[i + 1]):
            score[i] += mass[nbr[c]]
    uncovered = np.ones(n, np.bool_)
    chosen = np.zeros(n, np.bool_)
    min_d2 = np.full(n, np.inf)
    left = n
    for p in range(picks.shape[0]):
        best = -1
        if left:
            top = -1
            for i in range(n):
                if not chosen[i] and score[i] > top:
                    best, top = i, score[i]
        else:
            top_key = -1.0
            for i in range(n):
                if not chosen[i] and w[i] * min_d2[i] > top_key:
                    best, top_key = i, w[i] * min_d2[i]
        picks[p] = best
        chosen[best] = True
        for i in range(n):
            d2 = 0.0
            for d in range(f):
                t = pts[i, d] - pts[best, d]
                d2 += t * t
            min_d2[i] = min(min_d2[i], d2)
        for c in range(start[best], start[best + 1]):
            j = nbr[c]
            if uncovered[j]:
                uncovered[j] = False
                left -= 1
                for e in range(start[j], start[j + 1]):
                    score[nbr[e]] -= mass[j]


@numba.njit(cache=True, nogil=True)
def _assign(w, pts, picks, hist):
    """`hist [A, N]`: A nearest-centre assignments, the centres moved between them."""
    num_assign, n = hist.shape
    m, f = picks.shape[0], pts.shape[1]
    by_axis = pts.T.copy()  # [F, N]: the distance loops run over modes, vectorised
    centre = np.empty((m, f))
    for c in range(m):
        centre[c] = pts[picks[c]]
    acc = np.empty((m, f))
    mass = np.empty(m)
    d2 = np.empty(n)
    best_d2 = np.empty(n)
    for k in range(num_assign):
        if k:
            acc[:] = 0.0
            mass[:] = 0.0
            for j in range(n):
                c = hist[k - 1, j]
                mass[c] += w[j]
                for d in range(f):
                    acc[c, d] += w[j] * pts[j, d]
            for c in range(m):
                if mass[c] > 0:  # an empty centre stays where it is
                    for d in range(f):
                        centre[c, d] = acc[c, d] / mass[c]
        best_d2[:] = np.inf
        for c in range(m):
            d2[:] = 0.0
            for d in range(f):  # (summed over d in order, as everywhere)
                for j in range(n):
                    t = by_axis[d, j] - centre[c, d]
                    d2[j] += t * t
            for j in range(n):
                if d2[j] < best_d2[j]:  # ties to the lower centre
                    best_d2[j] = d2[j]
                    hist[k, j] = c
        if k and (hist[k] == hist[k - 1]).all():
            # Converged: the same members give the same centres, so every later assignment
            # is this one.
            for later in range(k + 1, num_assign):
                hist[later] = hist[k]
            break


@numba.njit(cache=True, nogil=True)
def _moments_batch(w, x, std, hist, total, mass, mu, var_out, last):
    for e in range(w.shape[0]):
        _moments(w[e], x[e], std[e], hist[e], total, mass[e], mu[e], var_out[e], last[e])


@numba.njit(cache=True, nogil=True)
def _moments(w, x, std, hist, total, mass, mu, var_out, last):
    num_assign, n = hist.shape
    m, dim = mu.shape
    masses = np.zeros((num_assign, m))
    for k in range(num_assign):
        for j in range(n):
            masses[k, hist[k, j]] += w[j]
    for c in range(m):
        last[c] = -1
        for k in range(num_assign):
            if masses[k, c] > 0:
                last[c] = k
        mass[c] = masses[num_assign - 1, c]
    mu[:] = 0.0
    var_out[:] = 0.0
    square = np.zeros((m, dim))
    for k in range(num_assign):
        if not (last == k).any():
            continue  # only a centre that later lost all its mass reads an earlier assignment
        for j in range(n):
            c = hist[k, j]
            if last[c] != k:
                continue
            for d in range(dim):
                xj = np.float64(x[j, d])
                mu[c, d] += w[j] * xj
                s_jd = np.float64(std[j, d])
                var_out[c, d] += w[j] * s_jd * s_jd
                if total:
                    square[c, d] += w[j] * xj * xj
    for c in range(m):
        if last[c] < 0:
            continue
        s = masses[last[c], c]
        for d in range(dim):
            mu[c, d] /= s
            var_out[c, d] /= s
            if total:  # E[x^2] - E[x]^2 in float64: ~1e-12 m^2 off for means ~100 m
                var_out[c, d] += max(square[c, d] / s - mu[c, d] * mu[c, d], 0.0)
