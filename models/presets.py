"""Model sizes as a registry of presets (timm-style): `PRESETS[name] -> WayformerConfig`.

Orchestration exposes every preset as a Hydra option (`model=<name>`, `student=<name>`), and
tests are parametrised over the registry, so a new preset is one entry here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

_POSITIVE_INTS = (
    "d_model",
    "num_heads",
    "num_encoder_layers",
    "num_decoder_layers",
    "num_latents",
    "num_modes",
    "ff_mult",
    "ensemble_heads",
)


@dataclass
class WayformerConfig:
    """Sizes of an early-fusion Wayformer (paper section 3 / 5.2).

    Input sizes (history steps, agents, polylines, ...) come from the dataset (`SceneSizes`), not
    from here.

    Attributes:
        d_model: Width of every token, latent and mode query.
        num_heads: Attention heads; must divide d_model.
        num_encoder_layers: Latent-query encoder layers, counted as in the Wayformer paper: the
            first cross-attends from the latents to the scene tokens, the rest are
            self-attention over the latents.
        num_decoder_layers: Decoder layers (self-attention over the mode queries, then
            cross-attention to the latents).
        num_latents: Learned latent queries of the encoder.
        num_modes: N, trajectories (mixture components) the model outputs.
        ff_mult: Feed-forward width as a multiple of d_model.
        dropout: Dropout in attention and feed-forward layers.
        log_std_bound: Predicted log-stds are squashed smoothly into [-bound, bound] so NLLs
            stay finite.
        ensemble_heads: E, decoders over the one shared encoder (the paper's bootstrap ensemble
            of predictor heads); each has its own N mode queries, so the model outputs E * N
            modes, head-major, each head weighted 1/E. Training gives each head its own
            bootstrap weights (`losses.groundtruth.bootstrap_loss`); the ensemble stage treats
            each head as a member. 1: the plain Wayformer.
    """

    d_model: int = 64
    num_heads: int = 4
    num_encoder_layers: int = 2
    num_decoder_layers: int = 2
    num_latents: int = 32
    num_modes: int = 16
    ff_mult: int = 4
    dropout: float = 0.0
    log_std_bound: float = 5.0
    ensemble_heads: int = 1

    def __post_init__(self) -> None:
        for name in _POSITIVE_INTS:
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.num_heads:
            raise ValueError(f"num_heads: {self.num_heads} does not divide d_model {self.d_model}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: must be in [0, 1), got {self.dropout}")
        if not self.log_std_bound > 0:
            raise ValueError(f"log_std_bound: must be > 0, got {self.log_std_bound}")

    @property
    def output_modes(self) -> int:
        """Modes of the model's output: N per head times E heads."""
        return self.num_modes * self.ensemble_heads


PRESETS: dict[str, WayformerConfig] = {
    # The paper's teacher: hidden 256, 2 encoder / 8 decoder layers, N_T = 64 modes.
    "paper_teacher": WayformerConfig(
        d_model=256,
        num_heads=8,
        num_encoder_layers=2,
        num_decoder_layers=8,
        num_latents=128,
        num_modes=64,
    ),
    # The paper's student: "all settings shared between teacher and student except for the
    # number of trajectory outputs" (section 5.2), with the 6 modes the metrics read.
    "paper_student": WayformerConfig(
        d_model=256,
        num_heads=8,
        num_encoder_layers=2,
        num_decoder_layers=8,
        num_latents=128,
        num_modes=6,
    ),
    # A teacher that trains in minutes on a laptop CPU.
    "cpu_teacher": WayformerConfig(),
    # A cheaper student with the 6 modes the metrics read.
    "student": WayformerConfig(
        d_model=48,
        num_heads=4,
        num_encoder_layers=1,
        num_decoder_layers=1,
        num_latents=16,
        num_modes=6,
    ),
    # For tests: as small as still exercises every code path (2 encoder layers: cross + self).
    "tiny": WayformerConfig(
        d_model=16,
        num_heads=2,
        num_encoder_layers=2,
        num_decoder_layers=1,
        num_latents=8,
        num_modes=6,
        ff_mult=2,
    ),
}


def get_preset(name: str) -> WayformerConfig:
    """A fresh copy of preset `name` (callers may mutate it)."""
    if name not in PRESETS:
        raise KeyError(f"model preset {name!r} unknown; known: {', '.join(sorted(PRESETS))}")
    return replace(PRESETS[name])
