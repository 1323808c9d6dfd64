"""The recipe of the codebooks shipped in ``nord_verl/assets`` (one source of truth).

``nord-verl build-codebook --default --vocab-size V`` runs :func:`build_shipped` and writes
the same bytes as the shipped file (same numpy version and CPU family; see docs/tokenizer.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from nord_verl.trajectory.codebook import DEFAULT_EPSILON, KDiscCodebook
from nord_verl.trajectory.synthetic import sample_mixture


@dataclass(frozen=True)
class ShippedRecipe:
    vocab_size: int
    epsilon: float  # [m] disc radius, mean corner distance
    seed: int = 0  # anchor order
    data_seed: int = 0  # synthetic trajectories
    n_trajectories: int = 62_500  # x 16 segments = 1,000,000 segments
    duration_s: float = 8.0  # [s] per trajectory

    @property
    def description(self) -> str:
        return (
            f"synthetic: nord_verl.trajectory.synthetic.sample_mixture(n={self.n_trajectories}, "
            f"seed={self.data_seed}, duration_s={self.duration_s}) with DEFAULT_MIX and DEFAULT_RANGES; "
            "rear-axle kinematic single-track ego trajectories at 10 Hz, 0-35 m/s"
        )


SHIPPED_RECIPES = {size: ShippedRecipe(size, DEFAULT_EPSILON[size]) for size in (512, 2048)}


def build_shipped(vocab_size: int, progress: bool = True) -> KDiscCodebook:
    """Rebuild the shipped codebook of ``vocab_size`` from its recipe."""
    if vocab_size not in SHIPPED_RECIPES:
        raise ValueError(f"shipped codebooks have vocab_size {sorted(SHIPPED_RECIPES)}, got {vocab_size}")
    recipe = SHIPPED_RECIPES[vocab_size]
    logs = sample_mixture(recipe.n_trajectories, seed=recipe.data_seed, duration_s=recipe.duration_s, progress=progress)
    return KDiscCodebook.build(
        logs,
        vocab_size=vocab_size,
        epsilon=recipe.epsilon,
        seed=recipe.seed,
        description=recipe.description,
        progress=progress,
    )
