"""Test helper: the reward-loop input that verl's agent loop builds for one rollout."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from verl import DataProto


def agent_loop_reward_input(prompt_ids: list[int], response_ids: list[int], fields: dict[str, Any]) -> DataProto:
    """One rollout as ``AgentLoopWorker._compute_score`` hands it to a reward-loop worker:
    the dataset row's non-tensor ``fields`` plus the agent loop's own fields."""
    prompts = torch.tensor(prompt_ids, dtype=torch.int64)
    responses = torch.tensor(response_ids, dtype=torch.int64)
    input_ids = torch.cat([prompts, responses])
    batch = TensorDict(
        {
            "prompts": prompts[None],
            "responses": responses[None],
            "attention_mask": torch.ones_like(input_ids)[None],
            "input_ids": input_ids[None],
            "position_ids": torch.arange(input_ids.numel())[None],
        },
        batch_size=1,
    )
    non_tensor = {key: np.array([value], dtype=object) for key, value in fields.items()}
    non_tensor.update(
        __num_turns__=np.array([2]),
        tool_extra_fields=np.array([{}], dtype=object),
        prompt_len=np.array([len(prompt_ids)]),
        response_len=np.array([len(response_ids)]),
    )
    return DataProto(batch=batch, non_tensor_batch=non_tensor)
