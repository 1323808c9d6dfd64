"""``compute_score`` bound to one benchmark, for ``reward.custom_reward_function.path``.

:mod:`nord_verl.rewards.waymo_reward` and :mod:`nord_verl.rewards.navsim_reward` (and the
plain files ``reward_fns/waymo_rfs.py``, ``reward_fns/navsim_pdm.py``) expose it; a sample
of another ``data_source`` is a configuration error there. For mixed data use
``pkg://nord_verl.rewards.nord_reward`` (``compute_score`` dispatches on ``data_source``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from nord_verl.rewards.nord_reward import benchmark_for, compute_score


def benchmark_compute_score(expected_data_source: str) -> Callable[..., dict[str, float]]:
    """A verl ``compute_score`` that accepts only samples of ``expected_data_source``."""
    benchmark_for(expected_data_source)

    def compute_benchmark_score(
        data_source: str,
        solution_str: str,
        ground_truth: Any,
        extra_info: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> dict[str, float]:
        if data_source != expected_data_source:
            raise ValueError(
                f"this reward function scores data_source {expected_data_source!r} only, got {data_source!r}; "
                "use pkg://nord_verl.rewards.nord_reward for mixed data"
            )
        return compute_score(data_source, solution_str, ground_truth, extra_info, **kwargs)

    compute_benchmark_score.__qualname__ = compute_benchmark_score.__name__ = "compute_score"
    compute_benchmark_score.__doc__ = (
        f"NoRD reward of one {expected_data_source} response: see nord_verl.rewards.nord_reward.compute_score."
    )
    return compute_benchmark_score
