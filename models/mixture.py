"""`TrajectoryMixture`: a Gaussian mixture over whole trajectories, the one core type.

Model outputs, teacher ensembles, aggregation input and output, and distillation targets are all
this type. It owns the math of the paper's section 4.1:

    p(s | Phi) = sum_n pi_n prod_t N(s_t | mu_t^n, w_var * Sigma_t^n)

with diagonal per-step 2-D Gaussians (Sigma = diag(exp(2 * log_std))). Every method is batched
over any leading dims and keeps the device of its inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class TrajectoryMixture:
    """A batch of trajectory GMMs.

    Attributes:
        logits: Unnormalised mode log-weights `[..., N]`; `probs()` is their softmax.
        mean: Per-step mode means `[..., N, T, 2]`.
        log_std: Per-step, per-axis log standard deviations `[..., N, T, 2]`.
    """

    logits: torch.Tensor
    mean: torch.Tensor
    log_std: torch.Tensor

    def __post_init__(self) -> None:
        if self.mean.dim() < 3 or self.mean.shape[-1] != 2:
            raise ValueError(f"mean: expected [..., N, T, 2], got {list(self.mean.shape)}")
        if self.log_std.shape != self.mean.shape:
            raise ValueError(
                f"log_std: shape {list(self.log_std.shape)} != mean {list(self.mean.shape)}"
            )
        if self.logits.shape != self.mean.shape[:-2]:
            raise ValueError(
                f"logits: shape {list(self.logits.shape)} does not match mean "
                f"{list(self.mean.shape)} (expected {list(self.mean.shape[:-2])})"
            )

    # -- shape -------------------------------------------------------------------------------
    @property
    def batch_shape(self) -> torch.Size:
        """The leading dims `[...]`."""
        return self.logits.shape[:-1]

    @property
    def num_modes(self) -> int:
        """N, the number of modes."""
        return self.logits.shape[-1]

    @property
    def num_steps(self) -> int:
        """T, the number of future steps."""
        return self.mean.shape[-2]

    # -- weights -----------------------------------------------------------------------------
    def log_probs(self) -> torch.Tensor:
        """Normalised log mixing weights `[..., N]`."""
        return torch.log_softmax(self.logits, dim=-1)

    def probs(self) -> torch.Tensor:
        """Mixing weights pi `[..., N]`, summing to 1 over N."""
        return torch.softmax(self.logits, dim=-1)

    def with_temperature(self, tau: float) -> TrajectoryMixture:
        """Tempers the mixing weights: pi_n ∝ pi_n^(1/tau), computed in log space.

        tau = 1 is the identity; tau -> inf tends to uniform weights (paper eq. 3).
        """
        if not tau > 0:
            raise ValueError(f"tau: must be > 0, got {tau}")
        return TrajectoryMixture(
            torch.log_softmax(self.log_probs() / tau, dim=-1), self.mean, self.log_std
        )

    # -- density -----------------------------------------------------------------------------
    def mode_log_prob(
        self, traj: torch.Tensor, valid: torch.Tensor | None = None, var_scale: float = 1.0
    ) -> torch.Tensor:
        """Log density of `traj` under each mode alone (no mixing weight).

        Args:
            traj: Trajectories `[..., T, 2]`, broadcastable against the batch shape.
            valid: Step validity `[..., T]` (bool); invalid steps contribute nothing.
            var_scale: Multiplies every variance (the paper's w_var); must be > 0.

        Returns:
            `[..., N]` log prod_t N(traj_t | mu_t^n, var_scale * Sigma_t^n).
        """
        if not var_scale > 0:
            raise ValueError(f"var_scale: must be > 0 for a density, got {var_scale}")
        log_std = self.log_std + 0.5 * math.log(var_scale)
        z = (traj.unsqueeze(-3) - self.mean) * torch.exp(-log_std)
        per_step = (-0.5 * z.square() - log_std - 0.5 * _LOG_2PI).sum(-1)  # [..., N, T]
        if valid is not None:
            per_step = per_step * valid.unsqueeze(-2).to(per_step.dtype)
        return per_step.sum(-1)

    def log_prob(
        self, traj: torch.Tensor, valid: torch.Tensor | None = None, var_scale: float = 1.0
    ) -> torch.Tensor:
        """Log density of whole trajectories under the mixture.

        Args:
            traj: Trajectories `[..., T, 2]` (extra leading dims broadcast, e.g. `[S, B, T, 2]`
                against a batch `[B]`).
            valid: Step validity `[..., T]` (bool) or None for all valid.
            var_scale: Multiplies every variance (w_var).

        Returns:
            `[...]` log sum_n pi_n prod_{t valid} N(traj_t | mu_t^n, var_scale * Sigma_t^n).
        """
        joint = self.log_probs() + self.mode_log_prob(traj, valid, var_scale)
        return torch.logsumexp(joint, dim=-1)

    # -- building ----------------------------------------------------------------------------
    @staticmethod
    def combine(
        mixtures: Sequence[TrajectoryMixture], weights: Sequence[float] | torch.Tensor | None = None
    ) -> TrajectoryMixture:
        """Concatenates the modes of K members into one mixture with weights w_k * pi_k.

        Members must share batch shape and T but may differ in N.

        Args:
            mixtures: K members.
            weights: w_k `[K]` or `[..., K]` (non-negative, normalised here); uniform if None.

        Returns:
            A mixture with sum_k N_k modes whose density is sum_k w_k p_k (paper eq. 4).
        """
        if not mixtures:
            raise ValueError("mixtures: need at least one member")
        first = mixtures[0]
        k = len(mixtures)
        for i, m in enumerate(mixtures):
            if m.batch_shape != first.batch_shape or m.num_steps != first.num_steps:
                raise ValueError(
                    f"mixtures[{i}]: batch {list(m.batch_shape)} x T={m.num_steps} does not match "
                    f"mixtures[0] {list(first.batch_shape)} x T={first.num_steps}"
                )
        if weights is None:
            log_w = torch.full((k,), -math.log(k), dtype=first.logits.dtype)
        else:
            w = torch.as_tensor(weights, dtype=first.logits.dtype)
            if w.shape[-1] != k or bool((w < 0).any()) or not bool(torch.isfinite(w).all()):
                raise ValueError(f"weights: need {k} finite non-negative values, got {w.tolist()}")
            log_w = torch.log(w / w.sum(-1, keepdim=True))
        log_w = log_w.to(first.logits.device)
        logits = torch.cat(
            [m.log_probs() + log_w[..., i : i + 1] for i, m in enumerate(mixtures)], dim=-1
        )
        return TrajectoryMixture(
            logits,
            torch.cat([m.mean for m in mixtures], dim=-3),
            torch.cat([m.log_std for m in mixtures], dim=-3),
        )

    def split(self, sizes: Sequence[int]) -> list[TrajectoryMixture]:
        """The inverse of `combine`: consecutive chunks of `sizes` modes, each renormalised.

        A multi-head model's output (its heads' modes, head-major) splits back into the heads'
        own mixtures: a chunk's weights are pi_n / sum of its chunk, whatever w_k it was given.
        """
        if sum(sizes) != self.num_modes or any(n < 1 for n in sizes):
            raise ValueError(f"sizes: need counts >= 1 summing to {self.num_modes}, got {sizes}")
        out, start = [], 0
        for n in sizes:
            part = slice(start, start + n)
            out.append(
                TrajectoryMixture(
                    torch.log_softmax(self.logits[..., part], dim=-1),
                    self.mean[..., part, :, :],
                    self.log_std[..., part, :, :],
                )
            )
            start += n
        return out

    def top(self, k: int) -> TrajectoryMixture:
        """The k most probable modes, most probable first, weights renormalised to sum to 1."""
        if not 1 <= k <= self.num_modes:
            raise ValueError(f"k: must be in [1, {self.num_modes}], got {k}")
        idx = torch.topk(self.logits, k, dim=-1).indices
        return self.gather(idx)

    def gather(self, idx: torch.Tensor) -> TrajectoryMixture:
        """Selects modes `idx [..., M]` per batch element; weights renormalised over them."""
        step_idx = idx[..., None, None].expand(*idx.shape, self.num_steps, 2)
        return TrajectoryMixture(
            torch.log_softmax(torch.gather(self.logits, -1, idx), dim=-1),
            torch.gather(self.mean, -3, step_idx),
            torch.gather(self.log_std, -3, step_idx),
        )

    # -- sampling ----------------------------------------------------------------------------
    def sample(
        self, n: int, var_scale: float = 1.0, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Draws n trajectories per batch element.

        Args:
            n: Samples per element.
            var_scale: Variance scale w_var; 0 returns the chosen modes' means (the paper's
                efficient approximation).
            generator: Optional torch generator for reproducibility (on the mixture's device).

        Returns:
            Samples `[n, ..., T, 2]`.
        """
        if var_scale < 0:
            raise ValueError(f"var_scale: must be >= 0, got {var_scale}")
        flat_p = self.probs().reshape(-1, self.num_modes)
        modes = torch.multinomial(flat_p, n, replacement=True, generator=generator)  # [B', n]
        modes = modes.T.reshape(n, *self.batch_shape)  # [n, ...]
        idx = modes[..., None, None, None].expand(n, *self.batch_shape, 1, self.num_steps, 2)
        mean = torch.gather(self.mean.expand(n, *self.mean.shape), -3, idx).squeeze(-3)
        if var_scale == 0:
            return mean
        log_std = torch.gather(self.log_std.expand(n, *self.log_std.shape), -3, idx).squeeze(-3)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + math.sqrt(var_scale) * torch.exp(log_std) * eps

    # -- plumbing ----------------------------------------------------------------------------
    def to(self, device: torch.device | str) -> TrajectoryMixture:
        """The same mixture on `device`."""
        return TrajectoryMixture(
            self.logits.to(device), self.mean.to(device), self.log_std.to(device)
        )

    def detach(self) -> TrajectoryMixture:
        """The same mixture, cut from the autograd graph (for teacher targets)."""
        return TrajectoryMixture(self.logits.detach(), self.mean.detach(), self.log_std.detach())
