"""MultiPath++ aggregation, the paper's "NMS" (section 4.3): a mixture of many modes -> M modes.

`aggregate` turns e.g. the 20 x 64 = 1280 modes of a tempered teacher ensemble into M_T modes in
two stages:

1. Greedy cover. The distance of two modes is the root-mean-square over the chosen horizons of
   |mu_i(h) - mu_j(h)| / threshold_h; they are neighbours when it is at most 1 (with a single
   horizon: endpoints within the threshold). Repeatedly pick the mode whose neighbourhood holds
   the most not-yet-covered probability mass and mark that neighbourhood covered. Once
   everything is covered and fewer than M modes are picked, pick by mass times squared distance
   to the nearest pick (a deterministic k-means++ step), so exactly M modes come out.
   `select="facility"` picks by another rule (not the paper's): greedy facility location,
   each pick the mode that most lowers the input mass's expected distance (the same scaled
   distance) to its nearest pick, the first the mass's weighted medoid. It aims the picks at
   best-of-M displacement (minADE, minFDE) rather than at covering dense neighbourhoods; one
   threshold for all horizons only scales the distance, so it changes neither the picks nor
   the k-means after them (per-horizon thresholds weight the horizons and do).
2. Refinement, `iterations` times, by `refine`; the picks are the start.
   - "kmeans" (default; the paper's "iterative refinement stage similar to KMeans clustering
     starting from the initial set of modes"): assign every input mode to its nearest centre by
     the cover's distance (ties to the lower centre), then move every centre to the
     probability-weighted mean of its members' means; its weight is their total mass. A centre
     left without mass stays where it is, with weight 0, and comes out with the parameters its
     members gave it the last time it had any (the pick's own mean and std if it never had).
     Variances are computed once, at the end, from the final members, per step and axis: their
     weighted mean variance (`variance="members"`), plus the weighted spread of their means
     around the centre (`"total"`, the law of total variance). The assignments read a centre at
     the horizons only, and a weighted mean's horizon points are its members' weighted mean
     horizon points, so the iterations run on the `[N, 2H]` horizon points and the whole
     trajectories are averaged once, at the end.
   - "em": soft EM of an M-component trajectory GMM fitted to the input modes taken as
     weighted points (their means, weights pi_j):
     E: responsibilities r_jm ∝ pi_m N(mu_j | mu_m, Sigma_m) over all T steps;
     M: pi_m = sum_j pi_j r_jm; mu_m = the r-weighted mean of the mu_j; Sigma_m by moment
     matching the r-weighted mixture of the input Gaussians, i.e. the mean input variance plus
     the spread of the input means around mu_m (law of total variance, per step and axis).
     It starts from the picks, each with the mass of the input modes nearest to it.
   - "none", or `iterations=0` with any method: the picks with the mass of the input modes
     nearest to them, each with its own mean and std.

Two implementations compute the cover and the k-means, held equal by the tests:
- `backend="numba"` (the default for CPU tensors; `models.aggregate_numba`): one example at a
  time, `torch.get_num_threads()` threads over the batch. The cover finds neighbour lists by
  sorting the modes along one coordinate and testing only the pairs close on it (a few % of
  the N^2 pairs for an ensemble's modes, all of them when every mode is within one threshold
  of every other), then keeps the greedy's scores up to date on the lists; k-means costs
  O(M N H) per iteration; the moments one float64 pass over the `[N, T, 2]` means and
  variances.
- `backend="torch"` (the default elsewhere, e.g. CUDA): batched. The neighbour matrix `[N, N]`
  is one `[N, 2H + 2] x [2H + 2, N]` float64 matmul on the horizon points (never `[N, N, T]`);
  the greedy is one mat-vec on it plus row updates that read each row at most once in all;
  k-means is `[N, M]` distances per iteration; the moments are `[M, N] x [N, 2T]` float64
  matmuls.
Soft EM is torch on every device: an iteration is two `[N, ~3T] x [~3T, M]` matmuls. So are
the facility-location picks: the `[N, N]` distances once, then one `[N, N]` pass per pick.
Memory: the torch cover, the torch moments and EM run on chunks of `max_pairs // N^2` examples
(the float64 `[chunk, N, N]` neighbour matrix plus the rows it gathers: 64 MiB by default); the
numba backend needs no chunks: per example, neighbour lists (a few % of N^2 indices, 8 bytes
each, for an ensemble), the `[N, 2H]` points and the `[A, N]` assignments, and it reads the
means and log stds in place.
Nothing is random: equal inputs give equal outputs. The greedy's scores are exact integers, so
its ties go to the lowest mode index, and distances are float64 on both backends, so they agree
except for a pair within ~1e-13 of the threshold or a mode that far from equidistant.

`endpoint_nms` is the cheap baseline (MTR-style): keep the most probable mode, drop every mode
whose endpoint lies within `threshold` of a kept one, repeat.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch

from models.mixture import TrajectoryMixture

# Default horizons as fractions of the future: 3, 5 and 8 s of WOMD's 8 s.
HORIZON_FRACTIONS = (3 / 8, 5 / 8, 1.0)
SELECT = ("cover", "facility")
REFINE = ("kmeans", "em", "none")
VARIANCE = ("members", "total")
BACKENDS = ("auto", "numba", "torch")
_MASS_QUANTA = 2.0**23  # see _quantized
_STD_BUFFER = 2**21  # elements of the numba moments' std buffer (8 MiB in float32)
# Above e^-40 (4e-18): the most mass a component gets from floored responsibilities alone.
_DEAD_MASS = 1e-15


def aggregate(
    mixture: TrajectoryMixture,
    num_modes: int,
    *,
    threshold: float | Sequence[float] = 2.0,
    horizons: Sequence[int] | None = None,
    iterations: int = 8,
    max_pairs: int = 2**22,
    refine: str = "kmeans",
    variance: str = "members",
    backend: str = "auto",
    select: str = "cover",
) -> TrajectoryMixture:
    """Aggregates a mixture of N modes into one of `num_modes` modes.

    Args:
        mixture: Input mixture `[..., N]` (e.g. `Ensemble` output).
        num_modes: M, the output modes; M == N returns `mixture` itself unchanged (nothing to
            aggregate, e.g. one teacher with N_T = M_T), M > N is an error.
        threshold: Neighbour distance in metres, one value or one per horizon (the distance is
            the RMS over horizons of displacement / threshold, neighbours at most 1).
        horizons: Future step indices at which distances are taken; default the steps at
            `HORIZON_FRACTIONS` of T (29, 49, 79 for T = 80).
        iterations: Refinement iterations; 0 returns the greedy picks with the mass of their
            nearest input modes, whatever `refine`.
        max_pairs: Sets the chunks of examples, so peak memory (not the result); see the module
            docstring.
        refine: "kmeans" (hard assignments, the paper's), "em" (soft EM) or "none".
        variance: With "kmeans": "members" (the members' weighted mean variance) or "total"
            (plus the spread of their means around the centre).
        backend: "numba" (CPU tensors only), "torch", or "auto" (numba on CPU, else torch).
            With `select="facility"` the picks and assignments are torch on every backend.
        select: The picks: "cover" (the paper's greedy cover) or "facility" (greedy
            facility location; see the module docstring).

    Returns:
        A mixture `[..., M]`, most probable mode first, probabilities summing to 1.
    """
    n = _check(mixture, num_modes, threshold)
    if num_modes == n:
        return mixture
    steps = _horizon_steps(mixture.num_steps, horizons)
    thr = torch.as_tensor(threshold, dtype=torch.float64, device=mixture.mean.device)
    thr = thr.expand(len(steps)) if thr.dim() == 0 else thr
    if thr.shape != (len(steps),):
        raise ValueError(f"threshold: need 1 or {len(steps)} values (one per horizon), got {thr}")
    if iterations < 0:
        raise ValueError(f"iterations: must be >= 0, got {iterations}")
    if max_pairs < 1:
        raise ValueError(f"max_pairs: must be >= 1, got {max_pairs}")
    for key, value, allowed in [
        ("refine", refine, REFINE),
        ("variance", variance, VARIANCE),
        ("backend", backend, BACKENDS),
        ("select", select, SELECT),
    ]:
        if value not in allowed:
            raise ValueError(f"{key}: must be one of {', '.join(allowed)}, got {value!r}")
    cpu = mixture.mean.device.type == "cpu"
    if backend == "numba" and not cpu:
        raise ValueError(f"backend: numba runs on CPU tensors, got {mixture.mean.device}")
    use_numba = backend == "numba" or (backend == "auto" and cpu)

    flat = _flatten(mixture)
    w, mean, log_std = flat.probs(), flat.mean, flat.log_std
    # The horizon points `x[..., cols] * scale` [B, N, 2H] (float64), scaled so that the
    # neighbour distance is their plain Euclidean distance.
    x = mean.flatten(2)  # [B, N, 2T]
    cols = torch.tensor([2 * s + axis for s in steps for axis in (0, 1)], device=x.device)
    scale = (1.0 / (thr * math.sqrt(len(steps)))).repeat_interleave(2)
    kmeans = refine == "kmeans" and iterations > 0
    num_assign = iterations if kmeans else 1
    pair_chunk = max(1, max_pairs // (n * n))
    if use_numba and select == "cover":
        picks, hist = _cover_and_assign_numba(w, x, cols, scale, num_modes, num_assign)
    else:
        pick = _greedy_cover if select == "cover" else _facility
        picks, hist = _by_chunks(
            lambda c: _pick_and_assign(
                pick, w[c], x[c].index_select(2, cols).double() * scale, num_modes, num_assign
            ),
            len(w),
            pair_chunk,
        )

    if kmeans:
        out = _kmeans_result(w, mean, log_std, picks, hist, variance, use_numba, pair_chunk)
    else:
        # The picks, each with the mass of the input modes nearest to it.
        start = w.new_zeros(len(w), num_modes).scatter_add_(1, hist[:, 0], w)
        log_pi = torch.log(start.clamp_min(torch.finfo(w.dtype).tiny))
        out = TrajectoryMixture(log_pi, *_gather(picks, mean, log_std))
    if refine == "em" and iterations:
        out = TrajectoryMixture(
            *_by_chunks(
                lambda c: _em(w[c], mean[c], log_std[c], picks[c], log_pi[c], iterations),
                len(w),
                pair_chunk,
            )
        )
    return _unflatten(out.top(num_modes), mixture.batch_shape)


def compile_kernels() -> None:
    """Compiles the numba kernels for the mixtures the pipeline aggregates (float32 and float64
    means), or loads them from numba's cache on disk if an earlier process wrote it.

    A process that aggregates first compiles them (~14 s of CPU on 2 busy cores; ~1 s to load
    from the cache), and the cache is written when a compile ends, so processes that start
    together on a fresh install each compile. `orchestration.run` calls this in a thread of the
    driver while the data is prepared, so the workers that aggregate later load the cache.
    """
    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(0)
        mean = torch.randn(2, 8, 4, 2, generator=g, dtype=dtype)
        mixture = TrajectoryMixture(torch.zeros(2, 8, dtype=dtype), mean, torch.zeros_like(mean))
        aggregate(mixture, 2, backend="numba")


def endpoint_nms(
    mixture: TrajectoryMixture, num_modes: int, *, threshold: float = 2.0
) -> TrajectoryMixture:
    """MTR-style NMS on endpoints, the cheap baseline to `aggregate`.

    Visits modes by probability; keeps one unless its endpoint lies within `threshold` metres
    of an already kept one. If fewer than M survive, the most probable dropped modes fill up.
    Kept modes keep their own mean and std; probabilities are renormalised over them.

    Args:
        mixture: Input mixture `[..., N]`.
        num_modes: M; M == N returns `mixture` unchanged, M > N is an error.
        threshold: Endpoint distance in metres.

    Returns:
        A mixture `[..., M]`, most probable mode first.
    """
    n = _check(mixture, num_modes, threshold)
    if num_modes == n:
        return mixture
    flat = _flatten(mixture)
    probs = flat.probs()
    end = flat.mean[:, :, -1]  # [B, N, 2]
    rows = torch.arange(probs.shape[0], device=probs.device)
    alive = torch.ones_like(probs, dtype=torch.bool)
    chosen = torch.zeros_like(alive)
    picks = []
    for _ in range(num_modes):
        # Probabilities are <= 1, so +2 ranks every surviving mode above every dropped one.
        key = (probs + 2 * alive).masked_fill(chosen, -1.0)
        pick = key.argmax(-1)
        picks.append(pick)
        chosen[rows, pick] = True
        alive &= (end - end[rows, pick][:, None]).norm(dim=-1) > threshold
    out = flat.gather(torch.stack(picks, -1)).top(num_modes)
    return _unflatten(out, mixture.batch_shape)


def _check(mixture: TrajectoryMixture, num_modes: int, threshold: float | Sequence[float]) -> int:
    n = mixture.num_modes
    if not mixture.logits.numel():
        raise ValueError(f"mixture: empty batch {list(mixture.batch_shape)}")
    if not 1 <= num_modes <= n:
        raise ValueError(f"num_modes: must be in [1, {n}] (the input's modes), got {num_modes}")
    if not all(t > 0 for t in torch.as_tensor(threshold).reshape(-1).tolist()):
        raise ValueError(f"threshold: must be > 0, got {threshold}")
    return n


def _horizon_steps(num_steps: int, horizons: Sequence[int] | None) -> list[int]:
    if horizons is None:
        return sorted({max(0, math.ceil(f * num_steps) - 1) for f in HORIZON_FRACTIONS})
    steps = list(horizons)
    if not steps or not all(0 <= s < num_steps for s in steps):
        raise ValueError(f"horizons: need step indices in [0, {num_steps}), got {horizons}")
    return steps


def _flatten(mixture: TrajectoryMixture) -> TrajectoryMixture:
    """The mixture with its batch dims flattened to one `[B]`."""
    n, t = mixture.num_modes, mixture.num_steps
    return TrajectoryMixture(
        mixture.logits.reshape(-1, n),
        mixture.mean.reshape(-1, n, t, 2),
        mixture.log_std.reshape(-1, n, t, 2),
    )


def _unflatten(mixture: TrajectoryMixture, batch_shape: torch.Size) -> TrajectoryMixture:
    m, t = mixture.num_modes, mixture.num_steps
    return TrajectoryMixture(
        mixture.logits.reshape(*batch_shape, m),
        mixture.mean.reshape(*batch_shape, m, t, 2),
        mixture.log_std.reshape(*batch_shape, m, t, 2),
    )


def _chunks(total: int, size: int) -> Iterator[slice]:
    return (slice(i, min(i + size, total)) for i in range(0, total, size))


def _by_chunks(fn, total: int, size: int) -> tuple[torch.Tensor, ...]:
    """`fn(chunk)` over chunks of the batch, its tuple of outputs concatenated along dim 0."""
    return tuple(torch.cat(p) for p in zip(*map(fn, _chunks(total, size)), strict=True))


def _quantized(w: torch.Tensor) -> torch.Tensor:
    # Masses as integer multiples of 2^-23: every greedy score is then an exact integer (in
    # float64 on torch, int64 on numba), so equal neighbourhood masses tie exactly and the
    # lowest index wins, whatever the summation order, device or backend.
    return torch.round(w * _MASS_QUANTA)


def _gather(picks: torch.Tensor, *modes: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The picked modes `[B, M, T, 2]` of each `[B, N, T, 2]` tensor."""
    idx = picks[..., None, None].expand(-1, -1, *modes[0].shape[2:])
    return tuple(x.gather(1, idx) for x in modes)


def _kmeans_result(
    w: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    picks: torch.Tensor,
    hist: torch.Tensor,
    variance: str,
    use_numba: bool,
    chunk: int,
) -> TrajectoryMixture:
    """The k-means output (unsorted) from the assignments `hist [B, A, N]`."""
    num_modes = picks.shape[1]
    if use_numba:
        mass, mu, var, last = _moments_numba(w, mean, log_std, hist, num_modes, variance)
    else:
        mass, mu, var, last = _moments(w, mean, log_std, hist, num_modes, variance, chunk)
    # A centre that never had mass keeps its pick's mean and std.
    dead = (last < 0)[..., None, None]
    pick_mean, pick_log_std = _gather(picks, mean, log_std)
    shape = pick_mean.shape
    return TrajectoryMixture(
        torch.log(mass.to(w.dtype).clamp_min(torch.finfo(w.dtype).tiny)),
        torch.where(dead, pick_mean, mu.view(shape).to(mean.dtype)),
        torch.where(dead, pick_log_std, (0.5 * var.log()).view(shape).to(mean.dtype)),
    )


def _pick_and_assign(
    pick: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
    w: torch.Tensor,
    points: torch.Tensor,
    num_modes: int,
    num_assign: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Torch backend of the picks (`pick`: `_greedy_cover` or `_facility`) and the k-means
    assignments, on weights `w [b, N]` and the float64 scaled points `[b, N, F]`: picks
    `[b, M]` and assignments `hist [b, A, N]`."""
    picks = pick(w, points, num_modes)
    return picks, _assign(w.double(), points, picks, num_assign)


def _facility(w: torch.Tensor, points: torch.Tensor, num_modes: int) -> torch.Tensor:
    """Greedy facility location: M mode indices `[b, M]` from weights `w [b, N]` and scaled
    points `[b, N, F]`, each pick the mode that most lowers sum_j w_j min_picks |x_j - x_pick|.

    Memory: the `[b, N, N]` float64 distances and one temporary of their size. Ties go to the
    lowest index (argmin's first minimum); a pick that lowers nothing (every mass already at
    distance 0) is the lowest unpicked index.
    """
    b, n, _ = points.shape
    rows = torch.arange(b, device=w.device)
    dist = torch.cdist(points, points)  # [b, N, N]: dist[j, i] = |x_j - x_i|
    w = w.double()[..., None]  # [b, N, 1]
    nearest = torch.full((b, n), math.inf, dtype=dist.dtype, device=dist.device)
    chosen = torch.zeros(b, n, dtype=torch.bool, device=w.device)
    picks = []
    for _ in range(num_modes):
        # the expected distance to the nearest pick if i were added, for every i
        cost = (w * torch.minimum(nearest[..., None], dist)).sum(1)  # [b, N]
        pick = cost.masked_fill_(chosen, math.inf).argmin(-1)
        picks.append(pick)
        chosen[rows, pick] = True
        nearest = torch.minimum(nearest, dist[rows, :, pick])
    return torch.stack(picks, -1)


def _greedy_cover(w: torch.Tensor, points: torch.Tensor, num_modes: int) -> torch.Tensor:
    """Stage 1: M mode indices `[b, M]` from weights `w [b, N]` and scaled points `[b, N, F]`."""
    b = w.shape[0]
    rows = torch.arange(b, device=w.device)
    within = _within(points)  # [b, N, N]: within[j, i] = 1 if a pick of i covers j
    mass = _quantized(w).double()
    score = torch.bmm(mass[:, None], within)[:, 0]  # the uncovered mass each pick would cover
    uncovered = torch.ones_like(w, dtype=torch.bool)
    chosen = torch.zeros_like(uncovered)
    min_d2 = torch.full_like(points[..., 0], math.inf)  # squared distance to the nearest pick
    w = w.double()
    picks = []
    for _ in range(num_modes):
        key = torch.where(uncovered.any(-1, keepdim=True), score, w * min_d2)
        pick = key.masked_fill_(chosen, -math.inf).argmax(-1)
        picks.append(pick)
        chosen[rows, pick] = True
        d2 = (points - points[rows, pick][:, None]).square().sum(-1)  # [b, N]
        min_d2 = torch.minimum(min_d2, d2)
        newly = (d2 <= 1.0) & uncovered
        uncovered ^= newly
        # Keep score_i = sum over uncovered j of mass_j within[j, i] by subtracting the rows of
        # the newly covered j only, so all iterations together read each row at most once.
        # (That holds whichever test decides "covered"; the direct d2 <= 1 may differ from
        # `within` by rounding at the threshold, and saves reading a column of it.) topk finds
        # the rows, padded with weight-0 ones where an example has fewer.
        k = int(newly.sum(-1).max())
        if k:
            m_new, idx = torch.topk(mass * newly, k, dim=-1, sorted=False)  # [b, k]
            score -= torch.bmm(m_new[:, None], within[rows[:, None], idx])[:, 0]
    return torch.stack(picks, -1)


def _within(points: torch.Tensor) -> torch.Tensor:
    """`[b, N, N]` 0/1 (float64): 1 where two points `[b, N, F]` (float64) are within 1.

    |p - q|^2 = |p|^2 + |q|^2 - 2 p.q as one matmul of [p, |p|^2, 1] against [-2q, 1, |q|^2],
    thresholded in place, after centring the points (fewer digits lost). Rounding may make it
    asymmetric by a hair at the threshold; the greedy reads it one way only (row j, column i:
    does a pick of i cover j).
    """
    points = points - points.mean(1, keepdim=True)
    sq = points.square().sum(-1, keepdim=True)
    one = torch.ones_like(sq)
    left = torch.cat([points, sq, one], -1)
    right = torch.cat([-2 * points, one, sq], -1)
    return torch.bmm(left, right.mT).le_(1.0)


def _assign(
    w: torch.Tensor, points: torch.Tensor, picks: torch.Tensor, num_assign: int
) -> torch.Tensor:
    """`hist [b, A, N]`: A nearest-centre assignments of the points `[b, N, F]` (weights `w`
    float64), the centres starting at the picks and moved to their members' weighted mean
    between assignments (an empty centre stays)."""
    b, _, f = points.shape
    m = picks.shape[1]
    centre = points[torch.arange(b, device=w.device)[:, None], picks]  # [b, M, F]
    hist = []
    for k in range(num_assign):
        if k:
            label = hist[-1]
            mass = w.new_zeros(b, m).scatter_add_(1, label, w)[..., None]
            acc = w.new_zeros(b, m, f).scatter_add_(
                1, label[..., None].expand(-1, -1, f), w[..., None] * points
            )
            centre = torch.where(mass > 0, acc / mass, centre)
        hist.append((points[:, :, None] - centre[:, None]).square().sum(-1).argmin(-1))
    return torch.stack(hist, 1)


def _moments(
    w: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    hist: torch.Tensor,
    num_modes: int,
    variance: str,
    chunk: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Torch backend of the k-means output: each centre's members' weighted moments.

    A centre's members are the modes the last assignment that gave it mass assigned to it.

    Args:
        w: Weights `[B, N]`.
        mean, log_std: The input modes `[B, N, T, 2]`.
        hist: Assignments `[B, A, N]`.
        num_modes: M.
        variance: "members" or "total".
        chunk: Examples per chunk (memory `[chunk, M, N]` and `[chunk, N, 2T]` float64).

    Returns:
        float64 masses `[B, M]` under the final assignment, means and variances `[B, M, 2T]`,
        and `last [B, M]`, the assignment the members come from (-1: none; mean and variance
        are then meaningless).
    """
    b, a, n = hist.shape
    w = w.double()
    masses = w.new_zeros(b, a, num_modes).scatter_add_(2, hist, w[:, None].expand(-1, a, -1))
    steps = torch.arange(a, device=w.device)[None, :, None]
    last = torch.where(masses > 0, steps, -1).amax(1)  # [B, M]

    def one_chunk(c: slice) -> tuple[torch.Tensor, torch.Tensor]:
        label = hist[c].gather(1, last[c].clamp_min(0)[..., None].expand(-1, -1, n))  # [b, M, N]
        centres = torch.arange(num_modes, device=w.device)[None, :, None]
        resp = (label == centres) * w[c, None]  # [b, M, N]: w_j where j is a member of m
        s = resp.sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
        x = mean[c].flatten(2).double()
        mu = torch.bmm(resp, x) / s
        var = torch.bmm(resp, torch.exp(2 * log_std[c].flatten(2).double())) / s
        if variance == "total":  # E[x^2] - E[x]^2 in float64: ~1e-12 m^2 off for means ~100 m
            var += (torch.bmm(resp, x.square()) / s - mu.square()).clamp_min(0)
        return mu, var

    mu, var = _by_chunks(one_chunk, b, chunk)
    return masses[:, -1], mu, var, last


def _cover_and_assign_numba(
    w: torch.Tensor,
    x: torch.Tensor,
    cols: torch.Tensor,
    scale: torch.Tensor,
    num_modes: int,
    num_assign: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The numba backend of `_pick_and_assign` with the cover, on the whole batch, from the
    means `x [B, N, 2T]` (it takes the points `x[..., cols] * scale` itself)."""
    from models import aggregate_numba  # here: numba loads (and compiles) on first use only

    b, n = w.shape
    picks = np.empty((b, num_modes), np.int64)
    hist = np.empty((b, num_assign, n), np.int64)
    aggregate_numba.cover_and_assign(
        w.detach().double().numpy(),
        _quantized(w.detach()).to(torch.int64).numpy(),
        x.detach().contiguous().numpy(),
        cols.numpy(),
        scale.numpy(),
        picks,
        hist,
        torch.get_num_threads(),
    )
    return torch.from_numpy(picks), torch.from_numpy(hist)


def _moments_numba(
    w: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    hist: torch.Tensor,
    num_modes: int,
    variance: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The numba backend of `_moments` (the same results, one pass over the inputs)."""
    from models import aggregate_numba

    b, n, t, _ = mean.shape
    mass = np.empty((b, num_modes))
    mu = np.empty((b, num_modes, 2 * t))
    var = np.empty_like(mu)
    last = np.empty((b, num_modes), np.int64)
    w64 = w.detach().double().numpy()
    x = mean.detach().reshape(b, n, 2 * t).contiguous()
    log_std = log_std.detach().reshape(b, n, 2 * t)
    # The stds by torch's vectorised exp (numba's scalar one takes 3x as long as all the rest),
    # a few examples at a time into one buffer (fresh pages for every example cost as much).
    chunk = max(1, _STD_BUFFER // (n * 2 * t))
    buffer = torch.empty(min(b, chunk), n, 2 * t, dtype=mean.dtype)
    for c in _chunks(b, chunk):
        std = torch.exp(log_std[c], out=buffer[: c.stop - c.start]).numpy()
        aggregate_numba.moments(
            w64[c], x[c].numpy(), std, hist[c].numpy(), variance == "total",
            mass[c], mu[c], var[c], last[c], torch.get_num_threads(),
        )  # fmt: skip
    return (torch.from_numpy(a) for a in (mass, mu, var, last))


def _em(
    w: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    picks: torch.Tensor,
    log_pi: torch.Tensor,
    iterations: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Soft EM on one chunk: weights `w [b, N]`, `mean, log_std [b, N, T, 2]`, starting from
    the picks `[b, M]` with log weights `log_pi [b, M]` -> (logits, mean, log_std) of M modes,
    unsorted."""
    b, _, t, _ = mean.shape
    num_modes = picks.shape[1]
    tiny = torch.finfo(w.dtype).tiny
    rows = torch.arange(b, device=w.device)[:, None]
    # EM on the flattened trajectories [b, N, D = 2T], centred per example for float32 accuracy.
    x = mean.flatten(2)
    centre = (w[..., None] * x).sum(1, keepdim=True)
    x = x - centre
    d = x.shape[-1]
    moments = torch.cat([x, x.square(), torch.exp(2 * log_std).flatten(2)], -1)  # [b, N, 3D]
    mu, var = x[rows, picks], moments[rows, picks, 2 * d :]  # [b, M, D]
    for i in range(iterations):
        # E-step: log pi_m + log N(x_j | mu_m, var_m) `[b, M, N]`, with sum_d (x - mu)^2 / var
        # expanded into one matmul against [x, x^2] and the per-m constants folded into it.
        prec = 1.0 / var
        const = log_pi - 0.5 * ((mu.square() * prec).sum(-1) + var.log().sum(-1))  # [b, M]
        coef = torch.cat([-2 * mu * prec, prec], -1)  # [b, M, 2D]
        log_joint = torch.baddbmm(const[..., None], coef, moments[..., : 2 * d].mT, alpha=-0.5)
        # Responsibilities below e^-40 of the best component's are raised to it (immaterial),
        # which keeps exp out of its slow range; mass made of nothing else counts as none.
        log_joint.clamp_(min=log_joint.amax(1, keepdim=True) - 40.0)
        resp = torch.softmax(log_joint, 1) * w[:, None]  # [b, M, N]: mass of input j in m
        # M-step: weighted first and second moments of the inputs, one matmul. E[x^2] - E[x]^2
        # loses float32 digits when modes spread far relative to their std; only the output's
        # variances need them, so the last M-step accumulates in float64.
        mass = resp.sum(-1)  # [b, M]
        acc = torch.float64 if i == iterations - 1 else resp.dtype
        avg = torch.bmm(resp.to(acc), moments.to(acc)) / mass.clamp_min(tiny)[..., None]
        mean_x, mean_x2, mean_var = avg.split(d, -1)
        # A component left without mass keeps its parameters (and a ~0 weight).
        alive = (mass > _DEAD_MASS)[..., None]
        mu = torch.where(alive, mean_x.to(mu.dtype), mu)
        spread = (mean_x2 - mean_x.square()).clamp_min(0)
        var = torch.where(alive, (mean_var + spread).to(var.dtype), var)
        log_pi = torch.log(mass.clamp_min(tiny))
    mu = (mu + centre).view(b, num_modes, t, 2)
    return log_pi, mu, 0.5 * var.log().view(b, num_modes, t, 2)
