"""Dr. GRPO advantage estimator and the asymmetric-clip PPO policy loss, in verl's terms.

Both are plain functions with verl's registry signatures; :mod:`nord_verl.register`
puts them into ``ADV_ESTIMATOR_REGISTRY["dr_grpo"]`` and ``POLICY_LOSS_REGISTRY["asym_clip"]``.

Dr. GRPO (Liu et al. 2025, "Understanding R1-Zero-Like Training"; NoRD §3): the
advantage of a response is its outcome reward minus the mean reward of its group, with
**no** division by the group std. The other half of Dr. GRPO, a token-sum loss divided by
a constant, is verl's ``loss_agg_mode=seq-mean-token-sum-norm`` with a fixed
``loss_scale_factor`` (set in the recipes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def group_ids(index: np.ndarray | list) -> tuple[torch.Tensor, int]:
    """Map group labels (verl's ``uid`` strings) to dense ids ``[B]`` and the number of groups."""
    _, inverse = np.unique(np.asarray(index, dtype=object).astype(str), return_inverse=True)
    inverse = inverse.reshape(-1)
    return torch.from_numpy(inverse.astype(np.int64)), int(inverse.max(initial=-1)) + 1


def compute_dr_grpo_outcome_advantage(
    token_level_rewards: torch.Tensor,  # [B, T]
    response_mask: torch.Tensor,  # [B, T]
    index: np.ndarray | None = None,  # [B] group label per response
    config: Any = None,
    **kwargs: Any,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantage = outcome reward − mean outcome reward of its group, broadcast over response tokens.

    A group of one response has no baseline to compare against and gets advantage 0
    (verl's ``grpo`` gives such a response its raw reward instead). Groups may have any
    sizes within one batch. Returns ``(advantages, returns)``, both ``[B, T]`` and equal.
    """
    if index is None:
        raise ValueError("dr_grpo needs `index` (the group uid of each response); the batch has no 'uid' field")
    scores = token_level_rewards.sum(dim=-1)  # [B]
    if len(index) != scores.shape[0]:
        raise ValueError(f"dr_grpo: index has {len(index)} entries for a batch of {scores.shape[0]} responses")
    with torch.no_grad():
        gid, num_groups = group_ids(index)
        gid = gid.to(scores.device)
        sums = torch.zeros(num_groups, dtype=scores.dtype, device=scores.device).index_add_(0, gid, scores)
        counts = torch.zeros(num_groups, dtype=scores.dtype, device=scores.device).index_add_(
            0, gid, torch.ones_like(scores)
        )
        advantage = scores - (sums / counts)[gid]
        advantage = torch.where(counts[gid] > 1, advantage, torch.zeros_like(advantage))
        advantages = advantage.unsqueeze(-1) * response_mask
    return advantages, advantages


def _config_value(config: Any, key: str, default: Any = None) -> Any:
    if config is None:
        return default
    if hasattr(config, "get"):
        return config.get(key, default)
    return getattr(config, key, default)


def clip_bounds(config: Any) -> tuple[float, float, float]:
    """``(clip_ratio_low, clip_ratio_high, clip_ratio_c)`` from an actor config, validated."""
    fallback = _config_value(config, "clip_ratio", 0.2)
    low = _config_value(config, "clip_ratio_low", None)
    high = _config_value(config, "clip_ratio_high", None)
    low = fallback if low is None else low
    high = fallback if high is None else high
    ratio_c = _config_value(config, "clip_ratio_c", 3.0)
    for key, value in (("clip_ratio_low", low), ("clip_ratio_high", high)):
        if not 0.0 < float(value) < 1.0:
            raise ValueError(
                f"asym_clip: actor_rollout_ref.actor.{key}={value} is out of range; it must lie in (0, 1)"
            )
    if not float(ratio_c) > 1.0:
        raise ValueError(f"asym_clip: actor_rollout_ref.actor.clip_ratio_c={ratio_c} must be > 1 (dual-clip bound)")
    return float(low), float(high), float(ratio_c)


def compute_policy_loss_asym_clip(
    old_log_prob: torch.Tensor,  # [B, T]
    log_prob: torch.Tensor,  # [B, T]
    advantages: torch.Tensor,  # [B, T]
    response_mask: torch.Tensor,  # [B, T]
    loss_agg_mode: str = "token-mean",
    config: Any = None,
    rollout_is_weights: torch.Tensor | None = None,  # [B, T]
) -> tuple[torch.Tensor, dict[str, float]]:
    """PPO clipped surrogate with ``clip(ratio, 1 − ε_low, 1 + ε_high)`` and dual clip for A < 0.

    Per token: ``max(−A·r, −A·clip(r, 1−ε_low, 1+ε_high))``, and for A < 0 additionally
    capped at ``−A·clip_ratio_c`` (dual-clip PPO, as verl's ``vanilla``). Aggregated by
    ``agg_loss(..., **config.global_batch_info)`` so data-parallel and micro-batch
    normalisation match verl's other losses. Metrics report the clipped fraction of each
    side separately: ``pg_clipfrac_low`` (r < 1−ε_low with A < 0) and ``pg_clipfrac_high``
    (r > 1+ε_high with A > 0).
    """
    from verl.trainer.ppo.core_algos import agg_loss
    from verl.utils.torch_functional import masked_mean

    low, high, ratio_c = clip_bounds(config)
    mask = response_mask.bool()
    log_ratio = torch.clamp(log_prob - old_log_prob, min=-20.0, max=20.0)
    ratio = torch.exp(log_ratio)

    unclipped = -advantages * ratio
    clipped = -advantages * torch.clamp(ratio, 1.0 - low, 1.0 + high)
    surrogate = torch.maximum(unclipped, clipped)
    dual = torch.minimum(surrogate, -advantages * ratio_c)
    pg_losses = torch.where(advantages < 0, dual, surrogate)
    if rollout_is_weights is not None:
        pg_losses = pg_losses * rollout_is_weights

    global_batch_info = _config_value(config, "global_batch_info", None) or {}
    pg_loss = agg_loss(loss_mat=pg_losses, loss_mask=mask, loss_agg_mode=loss_agg_mode, **global_batch_info)

    with torch.no_grad():
        clipped_active = clipped > unclipped
        clipped_high = clipped_active & (ratio > 1.0 + high)
        clipped_low = clipped_active & (ratio < 1.0 - low)
        dual_active = (surrogate > -advantages * ratio_c) & (advantages < 0)
        ratio_on_mask = ratio[mask]
        if ratio_on_mask.numel() == 0:
            ratio_on_mask = torch.ones(1, dtype=ratio.dtype, device=ratio.device)
        names = ("pg_clipfrac", "pg_clipfrac_high", "pg_clipfrac_low", "pg_clipfrac_lower", "ppo_kl", "ratio_mean", "ratio_max")
        values = torch.stack(
            [
                masked_mean(clipped_active.float(), mask),
                masked_mean(clipped_high.float(), mask),
                masked_mean(clipped_low.float(), mask),
                masked_mean(dual_active.float(), mask),
                masked_mean(-log_ratio, mask),
                ratio_on_mask.mean(),
                ratio_on_mask.max(),
            ]
        )
        # One device-to-host copy for all metrics instead of one sync per value.
        metrics = {f"actor/{name}": value for name, value in zip(names, values.tolist())}
    return pg_loss, metrics
