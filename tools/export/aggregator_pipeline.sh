#!/usr/bin/env bash
# The aggregator from scratch, in one command: data, pre-training, the four ablation fine-tunes, export, benchmark.
#
#   tools/export/aggregator_pipeline.sh DATA        # DATA: a scratch folder with room for ~10 GB
#
# Needs the export extra (pip install -e ".[export,sim,bench]") and the LiDAR sub-maps of the training twins in
# DATA/submaps (tools/export/make_submaps.py --max-range 50 --recorded-heights for rows pretrain to full, the
# 2026-12-14 model; see README.md in this folder). The shipped model's row long ran, as the shipped run did, on
# 80 m sub-maps (make_submaps.py's default, cut without --recorded-heights as session 24 cut them) of LONG_MAPS
# with the same query clouds, and is measured on maps built from the 80 m sub-maps of 07 and 10: they go to
# DATA/submaps80 (cut there when missing: set POSES to the KITTI poses folder, XX.txt; ~20-50 min on 2 cores)
# and DATA/aggcache80.
# Every step skips finished work, so the script can be re-run after an interruption. On a 2-core machine: ~1 h of
# camera rendering, ~15 min of VO, ~30 min of GPC caching, then the training runs (see PRETRAIN_STEPS /
# FINETUNE_STEPS / LONG_STEPS).
set -euo pipefail
DATA=${1:?usage: aggregator_pipeline.sh DATA}
HERE=$(cd "$(dirname "$0")" && pwd)
TRAIN_CAMERA=${TRAIN_CAMERA:-"06 09 05 03 00 08"} # camera twins rendered for fine-tuning queries (03: validation)
PRETRAIN_STEPS=${PRETRAIN_STEPS:-700}
FINETUNE_STEPS=${FINETUNE_STEPS:-500}
LONG_STEPS=${LONG_STEPS:-2000}       # the shipped model (session 27): row full fine-tuned 2,000 more steps
ALL_MAPS="00 01 02 03 04 05 06 07 08 09 10"
LONG_MAPS="00 01 03 04 05 06 08 09"  # row long's sub-maps: those of session 24's cache (02 was not cut there)

# 1. camera twins (same worlds as the LiDAR twins: seed 0) and the test twins' camera and LiDAR; the shipped models
#    were trained on twins with the pose files' heights kept (--recorded-heights; 07 and 10 are the same either way)
for s in $TRAIN_CAMERA; do
  [ -d "$DATA/twins_cam/sequences/$s" ] || voloc sim twin "$s" --no-lidar --seed 0 --recorded-heights --out "$DATA/twins_cam"
done
for s in 07 10; do
  [ -d "$DATA/twins_test/sequences/$s" ] || voloc sim twin "$s" --no-lidar --seed 0 --recorded-heights --out "$DATA/twins_test"
  [ -d "$DATA/twins_lidar/sequences/$s" ] || voloc sim twin "$s" --no-camera --seed 0 --recorded-heights --out "$DATA/twins_lidar"
done

# 2. our VO on them, cut into query clouds (5 m apart for training, the benchmark's 20 m for 07 and 10)
python "$HERE/make_queries.py" --twins "$DATA/twins_cam" --out "$DATA/queries" $TRAIN_CAMERA
python "$HERE/make_queries.py" --twins "$DATA/twins_test" --out "$DATA/queries_eval" --step 20 07 10

# 3. everything through the shipped GPC encoder, three yaw variants each (one for the test queries)
python "$HERE/aggregator_data.py" --submaps "$DATA/submaps" --queries "$DATA/queries" --out "$DATA/aggcache" $ALL_MAPS
python "$HERE/aggregator_data.py" --submaps "$DATA/submaps" --queries "$DATA/queries_eval" --out "$DATA/aggcache/eval" \
  --kinds qraw,qref --variants 1 07 10

# 3b. row long's data: the 80 m sub-maps of LONG_MAPS and of the test twins, cached beside the same query clouds
#     (a query cloud's cache does not depend on the sub-maps; 07's and 10's are the export's parity clouds)
missing=""
for s in $LONG_MAPS 07 10; do [ -f "$DATA/submaps80/$s/DONE" ] || missing="$missing $s"; done
if [ -n "$missing" ]; then
  [ -d "${POSES:-}" ] || { echo "aggregator_pipeline.sh: no 80 m sub-maps of$missing in $DATA/submaps80;" \
    "set POSES to the KITTI poses folder (XX.txt) to cut them" >&2; exit 2; }
  python "$HERE/make_submaps.py" --poses "$POSES" --out "$DATA/submaps80" --sequences $missing
fi
python "$HERE/aggregator_data.py" --submaps "$DATA/submaps80" --queries "$DATA/queries" --out "$DATA/aggcache80" \
  --kinds map $LONG_MAPS 07 10
mkdir -p "$DATA/aggcache80"
for f in "$DATA"/aggcache/qref-*.npz; do
  if [ -e "$f" ]; then ln -sf "$f" "$DATA/aggcache80/$(basename "$f")"; fi
done
[ -e "$DATA/aggcache80/eval" ] || [ -L "$DATA/aggcache80/eval" ] || ln -s "$DATA/aggcache/eval" "$DATA/aggcache80/eval"

# 4. LiDAR pre-training, then the ablation rows (the last one is the shipped model)
TRAIN="python $HERE/train_aggregator.py --hold-out 03 --places 16 --threads 2"
T="$TRAIN --cache $DATA/aggcache"
FT="--lr 3e-4"                                       # fine-tuning learning rate (head 10x)
$T --out "$DATA/runs/pretrain" --stage pretrain --steps "$PRETRAIN_STEPS" --fourier 6
$T --out "$DATA/runs/base" --stage finetune --init none --fourier 6 --loss vtol --queries qraw --steps "$FINETUNE_STEPS" $FT
$T --out "$DATA/runs/tl" --stage finetune --init "$DATA/runs/pretrain/last.pt" --loss vtol --queries qraw --steps "$FINETUNE_STEPS" $FT
$T --out "$DATA/runs/tl_combined" --stage finetune --init "$DATA/runs/pretrain/last.pt" --loss combined --queries qraw --steps "$FINETUNE_STEPS" $FT
$T --out "$DATA/runs/full" --stage finetune --init "$DATA/runs/pretrain/last.pt" --loss combined --queries qref --steps "$FINETUNE_STEPS" $FT
# the shipped model since session 27 (98 min at two threads; its 80 m sub-maps: see the top of this script)
$TRAIN --cache "$DATA/aggcache80" --out "$DATA/runs/long" --stage finetune --init "$DATA/runs/full/last.pt" \
  --loss combined --queries qref --steps "$LONG_STEPS" $FT

# 5. export each row, build the test maps with it and run the benchmark (rows 1-3 use unrefined queries)
for row in base tl tl_combined full long; do
  out="$DATA/export/$row"
  sub="$DATA/submaps"; cache="$DATA/aggcache"
  [ "$row" = long ] && { sub="$DATA/submaps80"; cache="$DATA/aggcache80"; }
  python "$HERE/export_aggregator.py" --checkpoint "$DATA/runs/$row/last.pt" --out "$out" --cache "$cache"
  flag=""; [ "$row" = full ] || [ "$row" = long ] || flag="--unrefined"
  for s in 07 10; do
    voloc build-map --submaps "$sub/$s" --out "$out/$s.vlmap" --aggregator "$out/aggregator.onnx" --force --no-progress
    voloc eval-recall --map "$out/$s.vlmap" --queries "$DATA/twins_test/sequences/$s" --lidar "$DATA/twins_lidar/sequences/$s" \
      --submaps "$sub/$s" --vo-cache "$DATA/queries_eval/$s/vo.npz" --aggregator "$out/aggregator.int8.onnx" \
      --aggregator-fp32 "$out/aggregator.onnx" --json "$out/recall_$s.json" --plot "$out/recall_$s.png" $flag
  done
done
echo "ablation results in $DATA/export/*/recall_*.json; copy $DATA/export/long/aggregator*.onnx to models/"
