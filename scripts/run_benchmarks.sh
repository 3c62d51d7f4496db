#!/usr/bin/env bash
# The paper's benchmarks, scene by scene, on a GPU machine:
#   preprocess (SAM + CLIP) -> fit-rgb (3DGS, 30k) -> fit-lang (latents, frozen AE) -> eval
# then the tables beside the paper's numbers (LERF loc 84.4 / IoU 51.6, 3D-OVS mIoU 93.3).
#
# Data (published releases, downloaded beforehand; this script never downloads):
#   LERF_ROOT  LangSplat's LERF-OVS release: $LERF_ROOT/<scene>/{images,sparse/0} and
#              $LERF_ROOT/label/<scene>/frame_*.json   (scenes ramen figurines teatime waldo_kitchen)
#   OVS_ROOT   3D-OVS: $OVS_ROOT/<scene>/{images,segmentations/{classes.txt,<view>/<class>.png}}
#              plus camera poses genls can read: sparse/0 (COLMAP) or transforms.json. The raw
#              release ships LLFF poses_bounds.npy: run COLMAP on images/ first (or use a
#              COLMAP-converted copy, e.g. the one Occam's LGS evaluates on).
#              (scenes bed bench room sofa lawn)
# Models:
#   AE         the pretrained generalized autoencoder (.safetensors, genls ae-pretrain elsewhere)
#   SAM_CKPT   sam_vit_h_4b8939.pth;  CLIP_PRETRAINED  laion2b_s34b_b88k or a local weights file
# Output:
#   OUT        work folder (default ./bench): <protocol>/<scene>/{scene.ply,lang.ply,eval.json,...}
#
# Every step after preprocess is skipped when its output exists, so an interrupted run resumes where it stopped.
# Usage: LERF_ROOT=... OVS_ROOT=... AE=ae.safetensors SAM_CKPT=sam_vit_h.pth scripts/run_benchmarks.sh
#        (set LERF_SCENES / OVS_SCENES to a subset, e.g. LERF_SCENES="ramen" OVS_SCENES="")
set -euo pipefail

GENLS=${GENLS:-genls}
OUT=${OUT:-bench}
AE=${AE:?set AE to the pretrained autoencoder (.safetensors)}
SAM_CKPT=${SAM_CKPT:?set SAM_CKPT to sam_vit_h_4b8939.pth}
CLIP_PRETRAINED=${CLIP_PRETRAINED:-laion2b_s34b_b88k}
LERF_SCENES=${LERF_SCENES-ramen figurines teatime waldo_kitchen}
OVS_SCENES=${OVS_SCENES-bed bench room sofa lawn}
ITERS=${ITERS:-30000}
FIT_LANG_METHOD=${FIT_LANG_METHOD:-}  # lift or gradient; empty: fit-lang's default
here=$(cd "$(dirname "$0")" && pwd)

run_scene() {  # protocol scene_dir label_dir name
  local proto=$1 scene=$2 labels=$3 name=$4 work="$OUT/$1/$4"
  mkdir -p "$work/logs"
  echo "== $proto $name" >&2
  # preprocess skips images whose feature file exists (resumable by itself)
  "$GENLS" preprocess "$scene" --sam-checkpoint "$SAM_CKPT" --clip-pretrained "$CLIP_PRETRAINED" \
    --json > "$work/logs/preprocess.json"
  [ -f "$work/scene.ply" ] || "$GENLS" fit-rgb "$scene" -o "$work/scene.ply" --iterations "$ITERS" \
      --json > "$work/logs/fit_rgb.json"
  [ -f "$work/lang.ply" ] || "$GENLS" fit-lang "$scene" "$work/scene.ply" --ae "$AE" -o "$work/lang.ply" \
      ${FIT_LANG_METHOD:+--method "$FIT_LANG_METHOD"} > "$work/logs/fit_lang.log"
  [ -f "$work/eval.json" ] || "$GENLS" eval "$work/lang.ply" --scene "$scene" --labels "$labels" \
      --protocol "$proto" --ae "$AE" --clip-pretrained "$CLIP_PRETRAINED" --name "$name" \
      --csv "$work/pairs.csv" --save-vis "$work/vis" --json > "$work/eval.json.tmp" \
    && mv "$work/eval.json.tmp" "$work/eval.json"
}

for s in $LERF_SCENES; do
  run_scene lerf "${LERF_ROOT:?set LERF_ROOT}/$s" "$LERF_ROOT/label/$s" "$s"
done
for s in $OVS_SCENES; do
  run_scene 3dovs "${OVS_ROOT:?set OVS_ROOT}/$s" "$OVS_ROOT/$s/segmentations" "$s"
done

shopt -s nullglob
results=("$OUT"/lerf/*/eval.json "$OUT"/3dovs/*/eval.json)
[ ${#results[@]} -gt 0 ] || { echo "no eval results under $OUT" >&2; exit 1; }
python "$here/paper_tables.py" "${results[@]}" --markdown "$OUT/tables.md" --json "$OUT/tables.json" --csv "$OUT/tables.csv"
