"""verl's own trainers on the NoRD CPU recipes: ``sft_trainer`` (torchrun), the model merger, ``main_ppo``.

One SFT run teaches a tiny Qwen2.5-VL the answer format (module fixture; it is the SFT test too);
one 2-step PPO run from that checkpoint, with validation before and after, is the RL test. Both are
launched as a user launches them (docs/cpu_training.md) and checked from verl's own logs and dumps.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nord_verl.cpu_backend.recipes import recipe_dir
from nord_verl.demo import verl_runs

SFT_STEPS = 100
RL_STEPS = 2
VOCAB = 128
VAL_KEYS = ("val-aux/navsim/pdm_score/mean@1", "val-aux/navsim/format/mean@1", "val-aux/navsim/length/mean@1",
            "val-aux/navsim/nc/mean@1", "val-aux/navsim/dac/mean@1", "val-aux/navsim/ep/mean@1")


def run(name: str, command: list[str], log: Path, metrics: Path) -> verl_runs.RunResult:
    return verl_runs.run_logged(name, command, log, metrics, threads=1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small synthetic world as verl parquet, with the demo's codebook and a prepared tiny model."""
    from nord_verl.data.prompt import PromptConfig
    from nord_verl.demo.pipeline import DemoConfig, build_codebook, prepare_model, write_parquet
    from nord_verl.demo.world import WorldSizes, build_world

    root = tmp_path_factory.mktemp("cpu_training")
    config = DemoConfig(out=str(root), world=WorldSizes(sft=32, rl=8, eval=8), codebook_vocab=VOCAB, progress=False)
    items = build_world(root / "data", config.world, seed=0, progress=False)
    codebook_path = root / "codebook.npz"
    codebook = build_codebook(items, VOCAB, codebook_path, seed=0, progress=False)
    prepared = prepare_model(root / "model", config, codebook_path)
    prompt_config = PromptConfig(vocab_size=VOCAB, codebook_path=str(codebook_path))
    files = write_parquet(items, root / "data" / "parquet", prompt_config, progress=False)
    return {"root": root, "items": items, "codebook": codebook, "codebook_path": codebook_path,
            "prepared": prepared, "prompt_config": prompt_config, "files": files}


@pytest.fixture(scope="module")
def sft(world):
    """verl SFT through torchrun on nord_sft_navsim_cpu, then verl's model merger."""
    root = world["root"]
    result = run("SFT", verl_runs.sft_command(world["files"]["sft_train"], world["files"]["sft_val"], world["prepared"],
                                              root / "sft", SFT_STEPS, batch_size=16, lr=5e-3, seed=0),
                 root / "sft.log", root / "sft_metrics.jsonl")
    merged = root / "sft_hf"
    run("merge", verl_runs.merge_command(verl_runs.last_saved_step(root / "sft"), merged), root / "merge.log", root / "merge_metrics.jsonl")
    verl_runs.copy_codebook_record(world["prepared"], merged)
    return {"result": result, "model": merged}


@pytest.fixture(scope="module")
def ppo(world, sft):
    """2 PPO steps of main_ppo on nord_navsim_cpu from the SFT checkpoint, saving the last step."""
    root = world["root"]
    command = verl_runs.rl_command("dr_grpo", world["files"]["rl_train"], world["files"]["rl_val"], sft["model"], root / "ppo",
                                   steps=RL_STEPS, prompts_per_step=2, ppo_epochs=2, group_size=8, lr=1e-3,
                                   codebook=world["codebook_path"], vocab_size=VOCAB, seed=0)
    command.append(f"trainer.save_freq={RL_STEPS}")
    return run("PPO", command, root / "ppo.log", root / "ppo_metrics.jsonl")


def test_sft_runs_through_verls_trainer_and_merges(sft) -> None:
    from nord_verl.model.checkpoint import read_checkpoint_info

    losses = [r["data"]["train/loss"] for r in sft["result"].records() if "train/loss" in r["data"]]
    assert len(losses) == SFT_STEPS
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    assert read_checkpoint_info(sft["model"]).vocab_size == VOCAB
    assert (sft["model"] / "model.safetensors").is_file()


def test_ppo_runs_two_steps_with_validation_and_reward_keys(ppo) -> None:
    records = ppo.records()
    steps = [r["data"]["training/global_step"] for r in records if "training/global_step" in r["data"]]
    assert steps == [1, 2]
    validations = [r["data"] for r in records if "val-aux/navsim/pdm_score/mean@1" in r["data"]]
    assert len(validations) == 2  # before the first step and after the last
    for data in validations:
        assert all(key in data for key in VAL_KEYS)
    assert "step:2" in ppo.log.read_text()


def test_rollout_log_probs_match_the_actor(ppo) -> None:
    train = [r["data"] for r in ppo.records() if "training/global_step" in r["data"]]
    for data in train:
        # log-ppl of the rollout's and the actor's log-probs of the same responses, fp32 on both sides
        assert abs(data["rollout_corr/log_ppl_abs_diff"]) < 1e-5, data["rollout_corr/log_ppl_abs_diff"]
        assert data["training/rollout_probs_diff_max"] < 1e-4
    # Step 2's rollouts come from the weights after step 1's update (lr 1e-3): only a working weight
    # sync keeps them this close to the actor.
    assert train[1]["actor/grad_norm"] > 0 or train[0]["actor/grad_norm"] > 0


def test_the_actor_weights_moved(world, sft, ppo) -> None:
    from safetensors.torch import load_file

    merged = world["root"] / "ppo_hf"
    run("merge RL", verl_runs.merge_command(world["root"] / "ppo" / f"global_step_{RL_STEPS}" / "actor", merged),
        world["root"] / "merge_rl.log", world["root"] / "merge_rl_metrics.jsonl")
    before, after = load_file(sft["model"] / "model.safetensors"), load_file(merged / "model.safetensors")
    assert before.keys() == after.keys()
    change = sum(float((after[k] - before[k]).abs().sum()) for k in before) / sum(v.numel() for v in before.values())
    assert change > 1e-6


def test_validation_answers_equal_greedy_generate_on_the_trained_checkpoint(world, sft, ppo) -> None:
    from nord_verl.demo.evaluate import validation_answers
    from nord_verl.demo.pipeline import MAX_RESPONSE_TOKENS
    from nord_verl.demo.policy import divergence_gaps, greedy_answers
    from nord_verl.demo.world import split_items
    from nord_verl.rewards.output_format import length_reward

    answers = validation_answers(world["root"] / "ppo" / "validation" / "0.jsonl")
    samples = [item.sample for item in split_items(world["items"], "eval")]
    direct = greedy_answers(sft["model"], samples, world["prompt_config"], world["codebook"], MAX_RESPONSE_TOKENS)
    sampled = {token: answers[token]["output"] for token in direct}
    # the checkpoint answers in format, so the comparison is a real one (positions matter)
    assert np.mean([length_reward(text, 8, VOCAB) > 0 for text in direct.values()]) >= 0.5
    # Validation samples at T = 0.01: it may leave the greedy path only where two logits nearly tie
    # (a 0.1 gap is taken with probability ~exp(-10)); wrong rope positions would differ everywhere.
    same = [token for token in direct if sampled[token] == direct[token]]
    assert len(same) >= 0.75 * len(direct)
    gaps = divergence_gaps(sft["model"], samples, world["prompt_config"], world["codebook"], sampled, direct)
    assert all(0.0 <= gap < 0.1 for gap in gaps.values()), gaps


def test_contract_command_runs_on_the_gpu_smoke_inputs(tmp_path) -> None:
    """The documented command on examples/gpu_smoke_data.py's inputs (random model: rewards 0)."""
    repo = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(repo / "examples" / "gpu_smoke_data.py"), "--out", str(tmp_path), "--sft-scenes", "2",
                    "--rl-scenes", "2", "--val-scenes", "2"], check=True, capture_output=True)
    inputs = json.loads((tmp_path / "smoke_inputs.json").read_text())
    command = [sys.executable, "-m", "verl.trainer.main_ppo", "--config-path", str(recipe_dir("navsim")), "--config-name", "nord_navsim_cpu",
               f"data.train_files={inputs['rl_train']}", f"data.val_files={inputs['rl_val']}",
               f"actor_rollout_ref.model.path={inputs['model']}", "trainer.total_training_steps=2",
               f"trainer.default_local_dir={tmp_path / 'ckpt'}", "algorithm.adv_estimator=grpo", "trainer.logger=[console,file]"]
    result = run("contract", command, tmp_path / "run.log", tmp_path / "metrics.jsonl")
    text = result.log.read_text()
    assert "step:2" in text and "val-aux/navsim/pdm_score/" in text and "val-aux/navsim/format/" in text
