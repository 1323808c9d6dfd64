"""Direct greedy generation with transformers: the demo's check of what verl's validation answered.

Each prompt is built with the project's one prompt builder (:mod:`nord_verl.data.prompt`) and
the checkpoint's chat template, as verl's RL dataset builds it, and run through the processor
with its images, so ``generate`` gets every input a plain transformers user would pass
(``pixel_values``, ``image_grid_thw``, ``mm_token_type_ids``). One prompt at a time, greedy, the
vision placeholders and padding rows banned as verl's rollouts ban them.
"""

from __future__ import annotations

from pathlib import Path

import torch
from PIL import Image

from nord_verl.data.prompt import PromptConfig, inference_messages
from nord_verl.data.sample import DrivingSample


def processor_inputs(processor, sample: DrivingSample, prompt_config: PromptConfig, codebook) -> dict[str, torch.Tensor]:
    """The processor's full output for the chat-templated prompt of ``sample`` (generation prompt appended)."""
    messages = inference_messages(sample, prompt_config, codebook=codebook)
    text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
    images = [Image.open(item["image"]).convert("RGB") for item in messages[0]["content"] if item["type"] == "image"]
    return dict(processor(text=[text], images=images, return_tensors="pt", return_mm_token_type_ids=True))


@torch.no_grad()
def greedy_answers(model_dir: str | Path, samples: list[DrivingSample], prompt_config: PromptConfig, codebook,
                   max_new_tokens: int) -> dict[str, str]:
    """Sample id -> the greedy answer of the checkpoint, decoded as verl's dumps decode it."""
    from transformers import AutoModelForImageTextToText, AutoProcessor, GenerationConfig
    from verl.workers.rollout.utils import get_vision_placeholder_token_ids

    processor = AutoProcessor.from_pretrained(model_dir)
    tokenizer = processor.tokenizer
    model = AutoModelForImageTextToText.from_pretrained(model_dir, dtype=torch.float32, attn_implementation="sdpa").eval()
    rows = model.get_output_embeddings().weight.shape[0]
    banned = sorted(set(get_vision_placeholder_token_ids(processor)) | set(range(len(tokenizer), rows)))
    config = GenerationConfig(do_sample=False, max_new_tokens=max_new_tokens, eos_token_id=tokenizer.eos_token_id,
                              pad_token_id=tokenizer.pad_token_id, suppress_tokens=banned)
    answers = {}
    for sample in samples:
        inputs = processor_inputs(processor, sample, prompt_config, codebook)
        out = model.generate(**inputs, generation_config=config)
        answers[sample.sample_id] = tokenizer.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True)
    return answers
