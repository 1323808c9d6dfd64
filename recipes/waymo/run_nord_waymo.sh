#!/usr/bin/env bash
# NoRD RL post-training on WaymoE2E: Dr. GRPO (default) or GRPO, Qwen2.5-VL-3B, FSDP + vLLM.
#
#   bash recipes/waymo/run_nord_waymo.sh                      # Dr. GRPO, paper settings
#   ALGO=grpo bash recipes/waymo/run_nord_waymo.sh            # GRPO baseline (std-normalised)
#   NNODES=4 bash recipes/waymo/run_nord_waymo.sh trainer.logger='[console,wandb]'
#
# Every trailing argument is passed to verl as a Hydra override.
set -xeuo pipefail

RECIPE_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=../common.sh
source "$RECIPE_DIR/../common.sh"

############################ user-adjustable ############################
ALGO=${ALGO:-dr_grpo}                                   # dr_grpo | grpo
MODEL_PATH=${MODEL_PATH:-$HOME/models/nord_waymo_sft}  # merged SFT checkpoint (HF format)
DATA_DIR=${DATA_DIR:-$HOME/data/nord/waymo}            # output of `nord-verl convert-waymo`
TRAIN_FILES=${TRAIN_FILES:-$(parquet_files "$DATA_DIR/val" rl_train)}  # 85 % of the rated val frames (split_waymo_rl)
VAL_FILES=${VAL_FILES:-$(parquet_files "$DATA_DIR/val" rl_val)}  # the other 15 %
CKPT_DIR=${CKPT_DIR:-$HOME/checkpoints/nord/waymo_${ALGO}}
NNODES=${NNODES:-1}
NGPUS_PER_NODE=${NGPUS_PER_NODE:-8}
TRAIN_BATCH_SIZE=${TRAIN_BATCH_SIZE:-256}               # prompts per step (paper: 256)
PPO_MINI_BATCH_SIZE=${PPO_MINI_BATCH_SIZE:-64}
ROLLOUT_N=${ROLLOUT_N:-8}                               # group size (paper: 8)
LR=${LR:-1e-6}                                          # paper: 1e-6
TOTAL_STEPS=${TOTAL_STEPS:-150}                         # paper: 150
MAX_PROMPT_LENGTH=${MAX_PROMPT_LENGTH:-2048}
MAX_RESPONSE_LENGTH=${MAX_RESPONSE_LENGTH:-32}
ROLLOUT_TP=${ROLLOUT_TP:-1}
GPU_MEMORY_UTILIZATION=${GPU_MEMORY_UTILIZATION:-0.5}
TRAJ_VOCAB=${TRAJ_VOCAB:-2048}                           # TRAJ tokens of the checkpoint (512: ablation)
CODEBOOK=${CODEBOOK:-null}                              # codebook file; null = shipped one of TRAJ_VOCAB
REWARD_WORKERS=${REWARD_WORKERS:-8}
INFER_BACKEND=${INFER_BACKEND:-vllm}
#########################################################################

case "$ALGO" in
  dr_grpo|grpo) ;;
  *) echo "ALGO must be dr_grpo or grpo, got '$ALGO'" >&2; exit 2 ;;
esac

DATA=(
  data.train_files="$TRAIN_FILES"
  data.val_files="$VAL_FILES"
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
  --config-name nord_waymo \
  "${DATA[@]}" \
  "${MODEL[@]}" \
  "${ALGORITHM[@]}" \
  "${ACTOR[@]}" \
  "${ROLLOUT[@]}" \
  "${REWARD[@]}" \
  "${TRAINER[@]}" \
  "$@"
