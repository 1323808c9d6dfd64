#!/usr/bin/env bash
# Turn one verl FSDP checkpoint step into a Hugging Face checkpoint (model + tokenizer + processor).
#
#   bash recipes/navsim/merge.sh ~/checkpoints/nord/navsim_sft/global_step_450
#   bash recipes/navsim/merge.sh ~/checkpoints/nord/navsim_dr_grpo/global_step_160/actor ~/models/nord_navsim_rl
#
# SFT checkpoints keep the weights directly in global_step_N/; RL checkpoints in global_step_N/actor/.
set -xeuo pipefail

STEP_DIR=${1:?usage: merge.sh STEP_DIR [TARGET_DIR]}
TARGET_DIR=${2:-$STEP_DIR/huggingface}
BACKEND=${BACKEND:-fsdp}

python3 -m verl.model_merger merge \
  --backend "$BACKEND" \
  --local_dir "$STEP_DIR" \
  --target_dir "$TARGET_DIR"

# The merger writes config, tokenizer and processor from STEP_DIR/huggingface; the config keeps the
# codebook record of prepare-checkpoint, which this check reads back.
python3 -c "import sys; from nord_verl.model.checkpoint import read_checkpoint_info; print(read_checkpoint_info(sys.argv[1]))" "$TARGET_DIR"
