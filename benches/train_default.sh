#!/usr/bin/env bash
# The stages behind python/mambavo/weights/default.pt (CPU, one thread, niced); see
# python/mambavo/weights/README.md for why each stage exists and where it was stopped.
# Stage 0 (the first shipped run) must exist in out/train_default. On the shared machine
# stage A (scheduled for 420 steps) was stopped at its step-50 checkpoint and A2 (150) at
# step 100; --stop-at reproduces exactly that (same schedule, same checkpoint).
set -euo pipefail
NICE="nice -n 15"
GMM='model__net_overrides={"gmm": {"corr_radius": 4, "corr_spacing": 1.5, "delta_scale": 4.0}}'
MATCHER320=(--set data__width=320 --set data__height=240 --set data__train_sequences=12
            --set data__cache_frames=720)
COMMON=(--threads 1 --device cpu --no-progress --val-every 0 --ckpt-every 25)

# A + A2: GIM matcher pre-training at 320x240
$NICE python -m mambavo train --preset default --out out/trainA --init out/train_default/model.pt \
    --steps 420 --pretrain-steps 420 --stop-at 50 "${COMMON[@]}" "${MATCHER320[@]}" \
    --set optim__lr=4e-4 --set optim__warmup=20
$NICE python -m mambavo train --preset default --out out/trainA2 --init out/trainA/model.pt \
    --steps 150 --pretrain-steps 150 --stop-at 100 "${COMMON[@]}" "${MATCHER320[@]}" \
    --set optim__lr=3e-4 --set optim__warmup=5 --set data__val_sequences=0
# B2: joint at 160x120 from A (its GMM is kept, its drifted matcher is not)
$NICE python -m mambavo train --preset default --out out/trainB --init out/trainA/model.pt \
    --steps 500 --pretrain-steps 0 "${COMMON[@]}" --plot --set "$GMM" \
    --set model__obs_noise_px=2.0 --set loss__epe_weight=0.2 --set loss__weight_anchor=1.0 \
    --set optim__lr=1.5e-3 --set optim__warmup=20 --set optim__matcher_lr_scale=0.05
# B3: GIM of A2 + GMM of B2, joint with the matcher frozen
python benches/train_merge.py --gim out/trainA2/model.pt --gmm out/trainB/model.pt \
    --out out/initB3.pt
$NICE python -m mambavo train --preset default --out out/trainB3 --init out/initB3.pt \
    --steps 600 --pretrain-steps 0 "${COMMON[@]}" --val-every 200 --plot --set "$GMM" \
    --set model__obs_noise_px=2.5 --set loss__epe_weight=0.2 --set loss__weight_anchor=1.0 \
    --set optim__lr=1e-3 --set optim__warmup=20 --set optim__matcher_lr_scale=0.0
cp out/trainB3/model.pt python/mambavo/weights/default.pt
python benches/train_concat_logs.py --out python/mambavo/weights/default_log.csv \
    stage0=out/train_default/log.csv:800 A=out/trainA/log.csv:50 \
    A2=out/trainA2/log.csv:100 B2=out/trainB/log.csv:500 B3=out/trainB3/log.csv
