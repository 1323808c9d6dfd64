#!/usr/bin/env bash
# Helpers shared by the NoRD launch scripts; sourced by them, not run on its own.

# parquet_files DIR NAME -> a Hydra list of NAME's parquet files in DIR: the shards listed by
# DIR/NAME.shards.json (what `nord-verl convert-navsim` / `convert-waymo` write), or DIR/NAME.parquet.
parquet_files() {
  local dir=$1 name=$2
  if [[ -f "$dir/$name.parquet" ]]; then
    printf "['%s']" "$dir/$name.parquet"
    return 0
  fi
  python3 -c 'import sys
from nord_verl.data.parquet import hydra_list, read_manifest
try:
    print(hydra_list(read_manifest(sys.argv[1], sys.argv[2])))
except FileNotFoundError as error:
    sys.exit(f"{error} (or set TRAIN_FILES / VAL_FILES to a Hydra list of parquet files)")' "$dir" "$name"
}
