#!/usr/bin/env bash
# NoRD supervised fine-tuning on WaymoE2E with verl's SFT trainer (torchrun); merge.sh turns a saved step into an HF checkpoint.
#
#   bash recipes/waymo/sft.sh                         # 8 GPUs on this node
#   NGPUS_PER_NODE=4 bash recipes/waymo/sft.sh trainer.total_epochs=1
#
# Every trailing argument is passed to verl as a Hydra override.
set -xeuo pipefail

RECIPE_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=../common.sh
source "$RECIPE_DIR/../common.sh"

############################ user-adjustable ############################
MODEL_PATH=${MODEL_PATH:-$HOME/models/nord_qwen2_5_vl_3b_traj2048}  # from `nord-verl prepare-checkpoint`
DATA_DIR=${DATA_DIR:-$HOME/data/nord/waymo}                        # from `nord-verl convert-waymo`
TRAIN_FILES=${TRAIN_FILES:-$(parquet_files "$DATA_DIR/training" sft_train)}  # 85 % of a 20 % frame sample (split_waymo_sft)
VAL_FILES=${VAL_FILES:-$(parquet_files "$DATA_DIR/training" sft_val)}  # the other 15 %
CKPT_DIR=${CKPT_DIR:-$HOME/checkpoints/nord/waymo_sft}
NNODES=${NNODES:-1}
NGPUS_PER_NODE=${NGPUS_PER_NODE:-8}
TRAIN_BATCH_SIZE=${TRAIN_BATCH_SIZE:-128}
MICRO_BATCH_SIZE=${MICRO_BATCH_SIZE:-8}
LR=${LR:-5e-5}
EPOCHS=${EPOCHS:-3}
MASTER_ADDR=${MASTER_ADDR:-127.0.0.1}
MASTER_PORT=${MASTER_PORT:-29500}
NODE_RANK=${NODE_RANK:-0}
#########################################################################

DATA=(
  data.train_files="$TRAIN_FILES"
  data.val_files="$VAL_FILES"
  data.train_batch_size="$TRAIN_BATCH_SIZE"
  data.micro_batch_size_per_gpu="$MICRO_BATCH_SIZE"
)

MODEL=(
  model.path="$MODEL_PATH"
)

OPTIM=(
  optim.lr="$LR"
)

TRAINER=(
  trainer.nnodes="$NNODES"
  trainer.n_gpus_per_node="$NGPUS_PER_NODE"
  trainer.total_epochs="$EPOCHS"
  trainer.default_local_dir="$CKPT_DIR"
)

torchrun \
  --nnodes="$NNODES" --nproc-per-node="$NGPUS_PER_NODE" --node-rank="$NODE_RANK" \
  --master-addr="$MASTER_ADDR" --master-port="$MASTER_PORT" \
  -m verl.trainer.sft_trainer \
  --config-path "$RECIPE_DIR" \
  --config-name nord_sft_waymo \
  "${DATA[@]}" \
  "${MODEL[@]}" \
  "${OPTIM[@]}" \
  "${TRAINER[@]}" \
  "$@"
