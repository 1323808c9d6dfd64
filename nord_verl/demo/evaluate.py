"""PDMS of a policy or a fixed planner on demo items, with NAVSIM's sub-metrics.

A policy is evaluated as in NoRD validation: one response per scene at temperature 0.01,
scored by the same NoRD reward path as training. A malformed response (r_l = 0) has no
trajectory and counts as PDMS 0 with every sub-metric 0, so the PDMS column is the mean
driving reward. Fixed planners (expert, expert through the codebook, constant velocity)
are scored with ``pdm_score_batch`` directly and bound the numbers from above and below.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from tqdm.auto import tqdm

from nord_verl.demo.policy import PromptTensors, generate
from nord_verl.demo.world import DemoItem

SUB_METRICS: tuple[str, ...] = ("nc", "dac", "ddc", "ttc", "ep", "comfort")
EVAL_TEMPERATURE = 0.01  # NoRD validation sampling temperature


@dataclass
class EvalResult:
    """Means over scenes; every field in [0, 1]."""

    pdms: float
    nc: float
    dac: float
    ddc: float
    ttc: float
    ep: float
    comfort: float
    format_rate: float  # responses with r_f = 0.25
    length_rate: float  # responses with exactly N tokens (r_l = 0.25)
    reward: float  # mean NoRD reward r
    per_scene_pdms: list[float]

    def row(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if k != "per_scene_pdms"}


def summarize(rewards: list[dict]) -> EvalResult:
    """Aggregate NoRD reward dicts (one per scene) into an :class:`EvalResult`."""
    column = lambda key: float(np.mean([r[key] for r in rewards]))
    return EvalResult(
        pdms=column("pdm_score"),
        **{k: column(k) for k in SUB_METRICS},
        format_rate=float(np.mean([r["format"] > 0 for r in rewards])),
        length_rate=float(np.mean([r["length"] > 0 for r in rewards])),
        reward=column("score"),
        per_scene_pdms=[float(r["pdm_score"]) for r in rewards],
    )


def evaluate_policy(policy, prompts: list[PromptTensors], score_group, seed: int, batch_size: int = 32, desc: str = "eval", progress: bool = True) -> tuple[EvalResult, list[str]]:
    """One response per prompt at temperature 0.01; returns the result and the decoded texts."""
    rewards, texts = [], []
    starts = range(0, len(prompts), batch_size)
    for start in tqdm(starts, desc=desc, disable=not progress):
        chunk = prompts[start : start + batch_size]
        responses = generate(policy.model, chunk, policy.pad_id, policy.eos_id, policy.image_token_id, policy.max_new_tokens, EVAL_TEMPERATURE, seed + start, policy.suppressed_ids)
        for offset, response in enumerate(responses):
            result = score_group(start + offset, [response])[0]
            rewards.append(result)
            texts.append(result.get("text", ""))
    return summarize(rewards), texts


@dataclass
class SampledResult:
    """A policy's sampled behaviour: ``samples`` responses per scene at ``temperature``."""

    temperature: float
    samples: int
    pdms_mean: float  # mean over scenes and samples
    pdms_best_of_n: float  # mean over scenes of the best sample (NAVSIM's best-of-N oracle)
    reward_mean: float
    length_rate: float


def evaluate_sampled(
    policy, prompts: list[PromptTensors], score_group, seed: int, samples: int = 8, temperature: float = 1.0, batch_prompts: int = 8, desc: str = "sampled", progress: bool = True
) -> SampledResult:
    """``samples`` responses per prompt at the rollout temperature: what RL actually optimises."""
    pdms, best, reward, length = [], [], [], []
    for start in tqdm(range(0, len(prompts), batch_prompts), desc=desc, disable=not progress):
        chunk = prompts[start : start + batch_prompts]
        repeated = [p for p in chunk for _ in range(samples)]
        responses = generate(
            policy.model, repeated, policy.pad_id, policy.eos_id, policy.image_token_id, policy.max_new_tokens, temperature, seed + start, policy.suppressed_ids
        )
        for offset in range(len(chunk)):
            group = score_group(start + offset, responses[offset * samples : (offset + 1) * samples])
            scores = [r["pdm_score"] for r in group]
            pdms += scores
            best.append(max(scores))
            reward += [r["score"] for r in group]
            length += [r["length"] > 0 for r in group]
    return SampledResult(temperature, samples, float(np.mean(pdms)), float(np.mean(best)), float(np.mean(reward)), float(np.mean(length)))


def evaluate_planner(items: list[DemoItem], poses_fn) -> EvalResult:
    """PDMS of ``poses_fn(item) -> poses[8, 3]`` (ego frame, 0.5 .. 4.0 s) on every item."""
    from nord_verl.rewards.pdm import pdm_score

    rewards = []
    for item in items:
        result = pdm_score(item.scene, poses_fn(item))
        metrics = {k: float(getattr(result, k)) for k in SUB_METRICS}
        rewards.append({"pdm_score": float(result.score), **metrics, "format": 0.25, "length": 0.25, "score": (0.5 + result.score) / 1.5})
    return summarize(rewards)


def constant_velocity(item: DemoItem) -> np.ndarray:
    """Keep the current speed and heading for 4 s (the usual NAVSIM lower baseline)."""
    t = 0.5 * np.arange(1, 9)  # [8] s
    speed = float(item.sample.velocity[0])
    return np.stack([speed * t, np.zeros_like(t), np.zeros_like(t)], axis=-1)
