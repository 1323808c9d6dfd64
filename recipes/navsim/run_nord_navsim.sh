#!/usr/bin/env bash
# NoRD RL post-training on NAVSIM: Dr. GRPO (default) or GRPO, Qwen2.5-VL-3B, FSDP + vLLM.
#
#   bash recipes/navsim/run_nord_navsim.sh                      # Dr. GRPO, paper settings
#   ALGO=grpo bash recipes/navsim/run_nord_navsim.sh            # GRPO baseline (std-normalised)
#   NNODES=4 bash recipes/navsim/run_nord_navsim.sh trainer.logger='[console,wandb]'
#
# Every trailing argument is passed to verl as a Hydra override.
set -xeuo pipefail

RECIPE_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=../common.sh
source "$RECIPE_DIR/../common.sh"

############################ user-adjustable ############################
ALGO=${ALGO:-dr_grpo}                                   # dr_grpo | grpo
MODEL_PATH=${MODEL_PATH:-$HOME/models/nord_navsim_sft}  # merged SFT checkpoint (HF format)
DATA_DIR=${DATA_DIR:-$HOME/data/nord/navsim}            # output of `nord-verl convert-navsim`
TRAIN_FILES=${TRAIN_FILES:-$(parquet_files "$DATA_DIR/navtrain" rl)}  # convert-navsim --name navtrain --paper-sets: the RL set
VAL_FILES=${VAL_FILES:-$(parquet_files "$DATA_DIR/navtest" rl)}  # convert-navsim --name navtest
VAL_MAX_SAMPLES=${VAL_MAX_SAMPLES:-2048}                  # validation prompts per test_freq (-1: all of navtest)
CKPT_DIR=${CKPT_DIR:-$HOME/checkpoints/nord/navsim_${ALGO}}
NNODES=${NNODES:-1}
NGPUS_PER_NODE=${NGPUS_PER_NODE:-8}
TRAIN_BATCH_SIZE=${TRAIN_BATCH_SIZE:-128}               # prompts per step (paper: 128)
PPO_MINI_BATCH_SIZE=${PPO_MINI_BATCH_SIZE:-32}
ROLLOUT_N=${ROLLOUT_N:-8}                               # group size (paper: 8)
LR=${LR:-5e-6}                                          # paper: 5e-6
TOTAL_STEPS=${TOTAL_STEPS:-160}                         # paper: 160
MAX_PROMPT_LENGTH=${MAX_PROMPT_LENGTH:-2048}
MAX_RESPONSE_LENGTH=${MAX_RESPONSE_LENGTH:-24}
ROLLOUT_TP=${ROLLOUT_TP:-1}
GPU_MEMORY_UTILIZATION=${GPU_MEMORY_UTILIZATION:-0.5}
TRAJ_VOCAB=${TRAJ_VOCAB:-2048}                           # TRAJ tokens of the checkpoint (512: ablation)
CODEBOOK=${CODEBOOK:-null}                              # codebook file; null = shipped one of TRAJ_VOCAB
REWARD_WORKERS=${REWARD_WORKERS:-16}
INFER_BACKEND=${INFER_BACKEND:-vllm}
#########################################################################

case "$ALGO" in
  dr_grpo|grpo) ;;
  *) echo "ALGO must be dr_grpo or grpo, got '$ALGO'" >&2; exit 2 ;;
esac

DATA=(
  data.train_files="$TRAIN_FILES"
  data.val_files="$VAL_FILES"
  data.val_max_samples="$VAL_MAX_SAMPLES"
  data.train_batch_size="$TRAIN_BATCH_SIZE"
  data.max_prompt_length="$MAX_PROMPT_LENGTH"
  data.max_response_length="$MAX_RESPONSE_LENGTH"
)

MODEL=(
  actor_rollout_ref.model.path="$MODEL_PATH"
)

ALGORITHM=(
  algorithm.adv_estimator="$ALGO"
)

ACTOR=(
  actor_rollout_ref.actor.optim.lr="$LR"
  actor_rollout_ref.actor.ppo_mini_batch_size="$PPO_MINI_BATCH_SIZE"
)

ROLLOUT=(
  actor_rollout_ref.rollout.name="$INFER_BACKEND"
  actor_rollout_ref.rollout.n="$ROLLOUT_N"
  actor_rollout_ref.rollout.tensor_model_parallel_size="$ROLLOUT_TP"
  actor_rollout_ref.rollout.gpu_memory_utilization="$GPU_MEMORY_UTILIZATION"
)

REWARD=(
  reward.num_workers="$REWARD_WORKERS"
  reward.reward_kwargs.codebook_vocab_size="$TRAJ_VOCAB"
  reward.reward_kwargs.codebook_path="$CODEBOOK"
)

TRAINER=(
  trainer.nnodes="$NNODES"
  trainer.n_gpus_per_node="$NGPUS_PER_NODE"
  trainer.total_training_steps="$TOTAL_STEPS"
  trainer.default_local_dir="$CKPT_DIR"
)

python3 -m verl.trainer.main_ppo \
  --config-path "$RECIPE_DIR" \
  --config-name nord_navsim \
  "${DATA[@]}" \
  "${MODEL[@]}" \
  "${ALGORITHM[@]}" \
  "${ACTOR[@]}" \
  "${ROLLOUT[@]}" \
  "${REWARD[@]}" \
  "${TRAINER[@]}" \
  "$@"
