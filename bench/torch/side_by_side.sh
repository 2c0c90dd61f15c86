#!/bin/bash
# The training update side by side with PyTorch on this machine, alternated:
#   [SHARDS=2] [SHARDS2=2] bench/torch/side_by_side.sh AAP_BIN PYTHON OUT.jsonl [ROUNDS]
# Each round runs, at 1 thread and then at 2, the PyTorch mirror
# (bench_torch_aap.py: AAP and EmbCLIP, visual with a learned and a frozen CNN,
# and particle) and `aap bench train` (the same six rows); one JSON line per run.
# SHARDS (default 1) splits each of our updates into that many shards, one
# rayon task each (`ppo.shards`); SHARDS2 (default SHARDS) sets it for the
# 2-thread runs alone, so `SHARDS2=2` measures each thread count as a run
# would be configured (one shard on one core, two on two). `summarize.py OUT.jsonl` prints the medians
# and the ratios.
set -e
BIN=$1; PY=$2; OUT=$3; ROUNDS=${4:-3}
HERE=$(cd "$(dirname "$0")" && pwd)
for r in $(seq "$ROUNDS"); do
  for th in 1 2; do
    for m in aap embclip; do
      for case in "" --frozen "--case particle"; do
        "$PY" "$HERE/bench_torch_aap.py" --model $m --threads $th --secs 4 $case |
          sed "s/^/{\"who\":\"torch\",\"round\":$r,\"row\":/;s/\$/}/" >> "$OUT"
      done
    done
    CANDLE_NUM_THREADS=$th RAYON_NUM_THREADS=$th "$BIN" bench train --models aap --seconds 4 --shards "$(if [ "$th" = 2 ]; then echo "${SHARDS2:-${SHARDS:-1}}"; else echo "${SHARDS:-1}"; fi)" --json |
      "$PY" -c "import json,sys; print(json.dumps(json.load(sys.stdin)))" |
      sed "s/^/{\"who\":\"candle\",\"round\":$r,\"threads\":$th,\"row\":/;s/\$/}/" >> "$OUT"
  done
done
