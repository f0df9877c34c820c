#!/usr/bin/env bash
# Reproduces the shipped Adroit checkpoints in checkpoints/ on a 2-core CPU (two lanes in
# parallel, one thread each).  Demos first (the observation-driven experts, the default):
#   rnrdp-demos adroit --env Relocate --n 100 --seed 0 --out data/adroit
#   rnrdp-demos adroit --env Door --n 100 --seed 0 --out data/adroit
# Settings (reduced from the paper to fit a CPU budget; recorded in each checkpoint), the same
# for RNR-DP and DP so that they compare at one model size and budget:
#   UNet down dims 32-64-128 with the full-resolution skip, step embedding 64, sample
#   prediction (at this budget epsilon prediction does not learn the observation
#   conditioning: docs/results/2026-12-15-relocate-study.md), RNR-DP f = 24 with min-SNR loss weighting
#   for Relocate (67% of 100 episodes; 63% / 65% at f = 32 / 16 weighted, 54% at f = 32
#   unweighted, 21% at f = 56) and the same for Door (61%; f = 56 unweighted 56%), DP T_p = 16 / T_a = 8
#   unweighted (min-SNR gave DP 71% against 73%), batch 64,
#   lr 5e-4 (500 warm-up steps, cosine), EMA, ITERS iterations, bf16 autocast where the CPU
#   has AMX/AVX512-BF16 (--precision auto), normaliser range floor 0.02 (the default).
# The StackCube pair predates this recipe and keeps its own (epsilon, f = 32): the recipe here
# ties it on StackCube (64% vs 65%, scripts/study-maniskill.sh), see docs/results/2026-12-15-rnrdp-settings.md.
# LANE=door-rgb trains the visual pair on Door camera demos (84x84 vil_camera RGB + the hand's
# 27 joint positions; rnrdp-demos adroit --env Door --obs rgb --size 84), same recipe, small-CNN
# encoder, whole frames (--crop none: the camera is fixed and the door moves a few pixels
# between episodes, less than random 73x73 crops shift it; DP 53% without crops, 22% with):
# checkpoints/door-rgb-rnrdp/ and door-rgb-dp/.
# Pass --resume to continue interrupted runs.
set -euo pipefail
cd "$(dirname "$0")/.."
# The state pairs: Relocate DP 98% / RNR-DP 95%, Door 97% / 99.8% over 400 seeds at 12000
# (80% / 70% and 48% / 61% at 4000).  The visual pair at 8000: RNR-DP 73%, DP-DDIM-8 88%
# (45% and 53% at 4000: docs/results/2026-12-25-camera-door-8k.md).
ITERS=${ITERS:-12000}
VISUAL_ITERS=${VISUAL_ITERS:-8000}
RELOCATE=${RELOCATE:-data/adroit/rnrdp/relocate/observed-v0}
DOOR=${DOOR:-data/adroit/rnrdp/door/observed-v0}
DOOR_RGB=${DOOR_RGB:-data/adroit/rnrdp/door/observed-rgb-84-v0}
HAMMER=${HAMMER:-data/adroit/rnrdp/hammer/observed-v0}
PEN=${PEN:-data/adroit/rnrdp/pen/planner-v0}
ROLLBALL=${ROLLBALL:-data/rollball/trajectory.h5}  # rnrdp-demos ms3 --env RollBall --n 500 --out data/rollball
PUSHT=${PUSHT:-data/pusht/trajectory.h5}  # rnrdp-demos ms3 --env PushT --n 500 --out data/pusht
# MS2_ASSET_DIR=data .venv-ms2/bin/rnrdp-demos ms2 --env PushChair --n 100 --out data/pushchair
#   (after .venv-ms2/bin/rnrdp-demos ms2-assets --out data: the stand-in chairs)
PUSHCHAIR=${PUSHCHAIR:-data/pushchair/trajectory.h5}
# rnrdp-demos maniskill --env StackCube --n 300 --out data/stackcube (the motion planner)
STACKCUBE=${STACKCUBE:-data/stackcube/trajectory.state.pd_ee_delta_pos.physx_cpu.h5}
OUTDIR=${OUTDIR:-checkpoints}  # a candidate pair elsewhere (OUTDIR=runs/cand) before it replaces a shipped one
COMMON=(--iters "$ITERS" --batch-size 64 --lr 5e-4 --down-dims 32,64,128 --full-res-skip
        --prediction-type sample --precision auto --device cpu --ckpt-every 500 --no-progress "$@")
export OMP_NUM_THREADS=1
mkdir -p "$OUTDIR/logs"
train() {  # name data task policy [extra...]
  local name=$1 data=$2 task=$3 policy=$4; shift 4
  .venv/bin/rnrdp-train --data "$data" --task "$task" --policy "$policy" --out "$OUTDIR/$name" \
    "${COMMON[@]}" "$@" > "$OUTDIR/logs/$name.log" 2>&1
  echo "[train-shipped] $name done: $(tail -n 1 "$OUTDIR/logs/$name.log")"
}
LANE=${LANE:-all}
if [ "$LANE" = all ] || [ "$LANE" = relocate ]; then
  ( train relocate-rnrdp "$RELOCATE" Relocate rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train relocate-dp "$RELOCATE" Relocate dp ) &
  wait
fi
if [ "$LANE" = all ] || [ "$LANE" = door ]; then
  ( train door-rnrdp "$DOOR" Door rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train door-dp "$DOOR" Door dp ) &
  wait
fi
if [ "$LANE" = hammer ]; then  # not part of "all": the Adroit Hammer pair (rnrdp-demos adroit --env Hammer --n 100)
  ( train hammer-rnrdp "$HAMMER" Hammer rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train hammer-dp "$HAMMER" Hammer dp ) &
  wait
fi
if [ "$LANE" = pen ]; then  # not part of "all": the Adroit Pen pair (rnrdp-demos adroit --env Pen --n 100 --workers 2:
  # the MPPI planner expert, rnrdp_sim.demos.adroit_pen)
  ( train pen-rnrdp "$PEN" Pen rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train pen-dp "$PEN" Pen dp ) &
  wait
fi
if [ "$LANE" = rollball ]; then  # not part of "all": the ManiSkill3 RollBall pair (DP: the preset's T_a = 4)
  ( train rollball-rnrdp "$ROLLBALL" RollBall rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train rollball-dp "$ROLLBALL" RollBall dp ) &
  wait
fi
if [ "$LANE" = pusht ]; then  # not part of "all": the ManiSkill3 PushT pair (DP: the paper's T_a = 1)
  ( train pusht-rnrdp "$PUSHT" PushT rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train pusht-dp "$PUSHT" PushT dp ) &
  wait
fi
if [ "$LANE" = pushchair ]; then  # not part of "all": the ManiSkill2 PushChair pair (stand-in assets)
  # RNR-DP at f = 56 (as shipped since 2026-12-15) with min-SNR, at 12000 iterations: RNR-DP
  # 16%, DP 37% (the 1500-iteration pair, uniform loss: 7% / 24%; docs/results/2026-12-25-pushchair-12k.md)
  ( train pushchair-rnrdp "$PUSHCHAIR" PushChair rnrdp --buffer-size 56 --loss-weight min-snr ) &
  ( train pushchair-dp "$PUSHCHAIR" PushChair dp ) &
  wait
fi
if [ "$LANE" = stackcube ]; then  # not part of "all": the shipped ManiSkill3 StackCube-v1 pair (2026-12-13)
  # its own recipe, older than the Adroit one: epsilon prediction, no full-resolution skip, no
  # normaliser floor, fp32, 6000 iterations, RNR-DP f = 32 (65% / DP 74%; the Adroit recipe at
  # 6000 ties it, 64% / 79%: docs/results/2026-12-15-rnrdp-settings.md)
  OLD=(--prediction-type epsilon --no-full-res-skip --norm-min-range 0 --precision fp32 --iters 6000)
  ( train stackcube-rnrdp "$STACKCUBE" StackCube rnrdp --buffer-size 32 "${OLD[@]}" ) &
  ( train stackcube-dp "$STACKCUBE" StackCube dp "${OLD[@]}" ) &
  wait
fi
if [ "$LANE" = stackcube-adroit ]; then  # not part of "all": StackCube-v1 at the Adroit recipe (OUTDIR=runs/cand)
  # at ITERS=12000: RNR-DP 50%, DP 72% (DDIM-8 73%), so the shipped pair keeps its recipe
  # (docs/results/2026-12-25-stackcube-12k.md)
  ( train stackcube-rnrdp "$STACKCUBE" StackCube rnrdp --buffer-size 24 --loss-weight min-snr ) &
  ( train stackcube-dp "$STACKCUBE" StackCube dp ) &
  wait
fi
if [ "$LANE" = relocate-baselines ]; then  # not part of "all": the paper's other baselines on Relocate
  # Streaming Diffusion Policy at the recipe; DP-EDM at UNet 64-128-256, since at 32-64-128
  # it cannot fit EDM's target (docs/results/2026-12-24-edm.md); Consistency Policy distilled
  # from that DP-EDM, as the papers' CPs are, for 4000 iterations at lr 1e-4 (38 min on a
  # shared core; docs/results/2026-12-24-edm.md)
  ( train relocate-sdp "$RELOCATE" Relocate sdp ) &
  ( train relocate-edm "$RELOCATE" Relocate edm --down-dims 64,128,256 ) &
  wait
  train relocate-cp "$RELOCATE" Relocate cp --teacher "$OUTDIR/relocate-edm" --iters 4000 --lr 1e-4
fi
if [ "$LANE" = door-baselines ]; then  # not part of "all": the Relocate baselines' recipes on Door
  # SDP (lock-step DDIM-8 96%, DDPM 94%: docs/results/2026-12-25-door-sdp.md); DP-EDM and CP
  # distilled from it (Heun-8 100%, CP-1 91%, CP-8 100%: docs/results/2026-12-25-door-cp.md)
  ( train door-sdp "$DOOR" Door sdp ) &
  ( train door-edm "$DOOR" Door edm --down-dims 64,128,256 ) &
  wait
  train door-cp "$DOOR" Door cp --teacher "$OUTDIR/door-edm" --iters 4000 --lr 1e-4
fi
if [ "$LANE" = door-rgb ]; then  # not part of "all": the visual pair
  # --p-ladder 0.3: 30% of samples on the laddering's level patterns, so a fresh session's
  # plan comes from the observation: 25% with --init ladder-matched, 8% without
  # (docs/results/2026-12-22-laddering.md)
  # --state-dropout 0.3: the state window blanked on 30% of samples, so the network reads its
  # camera (camera use 0.09 -> 1.29): 45% against 25% (docs/results/2026-12-24-camera-door.md)
  ( train door-rgb-rnrdp "$DOOR_RGB" Door rnrdp --buffer-size 24 --loss-weight min-snr --image-encoder small \
      --crop none --p-ladder 0.3 --state-dropout 0.3 --iters "$VISUAL_ITERS" ) &
  ( train door-rgb-dp "$DOOR_RGB" Door dp --image-encoder small --crop none --iters "$VISUAL_ITERS" ) &
  wait
fi
