"""The whole NoRD method in miniature: world -> codebook -> tiny VLA -> SFT -> GRPO vs Dr. GRPO.

:func:`run_demo` is what ``nord-verl demo`` runs; :class:`DemoConfig` holds every knob.
Both RL runs start from the same SFT weights with the same seed, prompts and budget; they
differ only in the advantage estimator and loss aggregation (see ``train.ALGORITHMS``).
"""

from __future__ import annotations

import copy
import json
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from nord_verl.data.prompt import PromptConfig
from nord_verl.demo.evaluate import EvalResult, SampledResult, constant_velocity, evaluate_planner, evaluate_policy, evaluate_sampled
from nord_verl.demo.policy import answer_ids, encode_prompt
from nord_verl.demo.train import ALGORITHMS, PolicyContext, RLConfig, RLStepLog, SFTConfig, run_rl, run_sft
from nord_verl.demo.world import DemoItem, WorldSizes, build_world, split_items

FUTURE_TOKENS = 8  # NAVSIM: 8 tokens = 4 s (DESIGN.md)


@dataclass(frozen=True)
class ModelConfig:
    """The tiny random-init Qwen2.5-VL (nord_verl.model.tiny)."""

    hidden_size: int = 64
    num_layers: int = 2


@dataclass(frozen=True)
class DemoConfig:
    """Everything a demo run depends on; the defaults finish in minutes on 2 CPU cores."""

    out: str = "demo_out"
    seed: int = 0
    world: WorldSizes = WorldSizes()
    codebook_vocab: int = 128  # TRAJ tokens; see docs/demo.md for why not the shipped 2048
    model: ModelConfig = ModelConfig()
    sft: SFTConfig = SFTConfig()
    rl: RLConfig = RLConfig()
    algorithms: tuple[str, ...] = ("grpo", "dr_grpo")
    # torch intra-op threads. The model is tiny, so one thread loses little; on a busy
    # machine two spinning OpenMP threads were measured up to 30x slower than one.
    threads: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        unknown = [a for a in self.algorithms if a not in ALGORITHMS]
        if unknown:
            raise ValueError(f"DemoConfig.algorithms: unknown {unknown}; choose from {sorted(ALGORITHMS)}")
        if self.codebook_vocab < 8 or self.codebook_vocab > 9999:
            raise ValueError(f"DemoConfig.codebook_vocab must be in [8, 9999] (TRAJ_dddd), got {self.codebook_vocab}")


@dataclass
class DemoSummary:
    """Results of a run (also written to ``summary.json``)."""

    config: dict
    timings: dict[str, float]
    sft_losses: list[float]
    evals: dict[str, EvalResult]
    sampled: dict[str, SampledResult]  # per policy: 8 samples per eval scene at temperature 1.0
    rl_logs: dict[str, list[RLStepLog]]
    policy_change: dict[str, float]  # mean |Δθ| from the SFT weights, per algorithm
    codebook: dict = field(default_factory=dict)  # the codebook's build metadata
    artifacts: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "config": self.config,
            "timings": self.timings,
            "sft_losses": self.sft_losses,
            "evals": {k: asdict(v) for k, v in self.evals.items()},
            "sampled": {k: asdict(v) for k, v in self.sampled.items()},
            "rl_logs": {k: [asdict(s) for s in v] for k, v in self.rl_logs.items()},
            "policy_change": self.policy_change,
            "codebook": self.codebook,
            "artifacts": self.artifacts,
        }


def build_codebook(items: list[DemoItem], vocab_size: int, path: Path, seed: int, progress: bool):
    """k-disc codebook of the training experts' 10 Hz futures (never the eval split)."""
    from nord_verl.trajectory import KDiscCodebook

    trajectories = np.stack([np.concatenate([np.zeros((1, 3)), item.expert_10hz]) for item in items if item.split != "eval"])  # [N, 41, 3]
    # With the builder's default disc radius the few segments of this set run out before the
    # vocabulary is full and the rest is filled by farthest-point sampling, which the builder
    # warns about. That is expected here; the split is recorded in the codebook's metadata and
    # the report. (docs/demo.md compares other radii and sizes.)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="k-disc pool emptied")
        codebook = KDiscCodebook.build(trajectories, vocab_size=vocab_size, seed=seed, description="nord-verl demo synthetic experts", progress=progress)
    codebook.save(path)
    return codebook


def prepare_policy(root: Path, config: DemoConfig, codebook_path: Path) -> tuple[PolicyContext, object]:
    """Random-init tiny Qwen2.5-VL -> checkpoint preparation (TRAJ tokens, Hewitt init) -> loaded model."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from nord_verl.model.checkpoint import prepare_checkpoint
    from nord_verl.model.tiny import save_tiny_qwen2_5_vl

    base = save_tiny_qwen2_5_vl(root / "base", seed=config.seed, hidden_size=config.model.hidden_size, num_layers=config.model.num_layers)
    prepared = root / "nord"
    prepare_checkpoint(base, prepared, vocab_size=config.codebook_vocab, codebook_path=codebook_path, seed=config.seed, progress=config.progress)
    processor = AutoProcessor.from_pretrained(prepared)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(prepared)
    model.eval()
    tokenizer = processor.tokenizer
    vision_tokens = ("<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")
    padding_rows = range(len(tokenizer), model.get_input_embeddings().weight.shape[0])
    policy = PolicyContext(
        model=model,
        pad_id=tokenizer.pad_token_id,
        eos_id=tokenizer.eos_token_id,
        image_token_id=model.config.image_token_id,
        max_new_tokens=2 * FUTURE_TOKENS,  # 8 tokens, 7 separating spaces, EOS
        suppressed_ids=tuple(tokenizer.convert_tokens_to_ids(list(vision_tokens))) + tuple(padding_rows),
    )
    return policy, processor


def make_scorer(items: list[DemoItem], tokenizer, codebook, prompt_config):
    """``score_group(item_index, responses) -> list[reward dict]`` on the real NoRD reward path.

    Each item becomes the verl RL row the parquet writer would store (``rl_row``); the
    reward gets that row's ``data_source``, ``reward_model.ground_truth`` and
    ``extra_info``, and the responses decoded with ``skip_special_tokens=True``, as verl's
    reward loop hands them to ``compute_score``.
    """
    from nord_verl.data.parquet import rl_row
    from nord_verl.data.prompt import image_entry
    from nord_verl.rewards.nord_reward import nord_rewards

    rows = [
        rl_row(item.sample, [image_entry(image, prompt_config) for image in item.sample.images], prompt_config, i, item.split, codebook)
        for i, item in enumerate(items)
    ]

    def score_group(index: int, responses: list[list[int]]) -> list[dict]:
        row = rows[index]
        texts = tokenizer.batch_decode(responses, skip_special_tokens=True)
        results = nord_rewards(row["data_source"], texts, row["reward_model"]["ground_truth"], row["extra_info"], codebook)
        return [{**r, "text": t} for r, t in zip(results, texts)]

    return score_group


def _save_checkpoint(model: torch.nn.Module, processor, path: Path) -> None:
    """A Hugging Face checkpoint (model, tokenizer, processor), loadable like the prepared one."""
    model.save_pretrained(path)
    processor.save_pretrained(path)


def _mean_abs_change(model: torch.nn.Module, reference: dict[str, torch.Tensor]) -> float:
    total, count = 0.0, 0
    for name, param in model.state_dict().items():
        total += float((param - reference[name]).abs().sum())
        count += param.numel()
    return total / count


def run_demo(config: DemoConfig = DemoConfig()) -> DemoSummary:
    """Run every stage, write the report under ``config.out``; returns the summary."""
    from nord_verl.demo.report import write_report

    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    root = Path(config.out)
    root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    start = clock

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    items = build_world(root / "data", config.world, config.seed, progress=config.progress)
    lap("world")
    codebook_path = root / "codebook" / f"kdisc_{config.codebook_vocab}.npz"
    codebook_path.parent.mkdir(parents=True, exist_ok=True)
    codebook = build_codebook(items, config.codebook_vocab, codebook_path, config.seed, config.progress)
    lap("codebook")
    policy, processor = prepare_policy(root / "model", config, codebook_path)
    prompt_config = PromptConfig(vocab_size=config.codebook_vocab, codebook_path=str(codebook_path))
    prompts = [encode_prompt(processor, item.sample, prompt_config, codebook) for item in tqdm(items, desc="prompts", disable=not config.progress)]
    lap("model_and_prompts")

    splits = {s: [i for i, item in enumerate(items) if item.split == s] for s in ("sft", "rl", "eval")}
    eval_items = split_items(items, "eval")
    eval_prompts = [prompts[i] for i in splits["eval"]]
    eval_scorer = make_scorer(eval_items, processor.tokenizer, codebook, prompt_config)
    evals: dict[str, EvalResult] = {
        "constant velocity": evaluate_planner(eval_items, constant_velocity),
        "expert": evaluate_planner(eval_items, lambda item: item.sample.future_poses),
        "expert via codebook": evaluate_planner(eval_items, lambda item: codebook.decode_2hz(codebook.encode(item.sample.future_poses[None]))[0]),
    }
    lap("baselines")

    sft_prompts = [prompts[i] for i in splits["sft"]]
    sft_answers = [answer_ids(processor.tokenizer, items[i].sample, prompt_config, codebook) for i in splits["sft"]]
    sft_losses = run_sft(policy, sft_prompts, sft_answers, config.sft, config.seed, config.progress)
    lap("sft")
    evals["SFT"], _ = evaluate_policy(policy, eval_prompts, eval_scorer, config.seed, desc="eval SFT", progress=config.progress)
    sampled = {"SFT": evaluate_sampled(policy, eval_prompts, eval_scorer, config.seed, config.rl.group_size, config.rl.temperature, desc="sampled SFT", progress=config.progress)}
    lap("eval_sft")
    sft_state = copy.deepcopy(policy.model.state_dict())
    _save_checkpoint(policy.model, processor, root / "model" / "sft")

    rl_items = split_items(items, "rl")
    rl_prompts = [prompts[i] for i in splits["rl"]]
    rl_scorer = make_scorer(rl_items, processor.tokenizer, codebook, prompt_config)
    rl_logs: dict[str, list[RLStepLog]] = {}
    policy_change: dict[str, float] = {}
    for name in config.algorithms:
        spec = ALGORITHMS[name]
        policy.model.load_state_dict(sft_state)
        torch.manual_seed(config.seed)
        rl_logs[name] = run_rl(policy, spec, rl_prompts, rl_scorer, config.rl, config.seed, config.progress)
        lap(f"rl_{name}")
        policy_change[name] = _mean_abs_change(policy.model, sft_state)
        _save_checkpoint(policy.model, processor, root / "model" / name)
        label = f"SFT + {spec.name}"
        evals[label], _ = evaluate_policy(policy, eval_prompts, eval_scorer, config.seed, desc=f"eval {spec.name}", progress=config.progress)
        sampled[label] = evaluate_sampled(
            policy, eval_prompts, eval_scorer, config.seed, config.rl.group_size, config.rl.temperature, desc=f"sampled {spec.name}", progress=config.progress
        )
        lap(f"eval_{name}")
    timings["total"] = time.perf_counter() - start

    summary = DemoSummary(
        config=_config_dict(config),
        timings=timings,
        sft_losses=sft_losses,
        evals=evals,
        sampled=sampled,
        rl_logs=rl_logs,
        policy_change=policy_change,
        codebook=dict(codebook.metadata),
    )
    summary.artifacts = write_report(root, summary)
    (root / "summary.json").write_text(json.dumps(summary.to_json(), indent=1))
    summary.artifacts["summary"] = str(root / "summary.json")
    return summary


def _config_dict(config: DemoConfig) -> dict:
    return json.loads(json.dumps(asdict(config), default=str))
