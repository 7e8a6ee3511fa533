#!/usr/bin/env bash
# The robustness recipe (docs/learning.md, "Robustness"): broad training data, the robustness sets, the
# shipped M1 and M2 trained on, a view head and an M3 for the new M1, exports and their evaluation.
# Every step is skipped when its output exists, and training resumes from its checkpoint: run it again
# after an interruption. Run from the repository root:  nice -n 19 bash scripts/robustness-recipe.sh
set -euo pipefail
F=.venv/bin/follower
BROAD=(--minutes 0.75 --test-sessions 0 --workers 2 --standoff 0.8 3.5 --bystanders 0 3 --crowd-behind 0.3
       --dark-gap 20 --dark-seconds 1 6 --dark-level 0.01 0.04 --look-away 3 --no-progress)
step() { echo "== $(date -u +%H:%M:%S) $*"; }

[ -e data/broad-100.h5 ] || { step "acquire broad-100"; $F sim acquire --users 100 --seed 31 "${BROAD[@]}" --out data/broad-100.h5; }
[ -e data/broad-40b.h5 ] || { step "acquire broad-40b"; $F sim acquire --users 40 --seed 32 "${BROAD[@]}" --out data/broad-40b.h5; }
[ -e data/broad-300.h5 ] || { step "acquire broad-300"; $F sim acquire --users 300 --seed 35 "${BROAD[@]}" --out data/broad-300.h5; }
[ -e data/broad-view-120.h5 ] || { step "acquire broad-view-120"; $F sim acquire --users 120 --seed 34 "${BROAD[@]}" --out data/broad-view-120.h5; }
[ -e data/test-users.h5 ] || { step "acquire the standard test set"; $F sim acquire --users 36 --minutes 1 --seed 9001 --test-sessions 0 --workers 2 --no-progress --out data/test-users.h5; }
step "robustness sets"; $F experiments robustness make --dir data
[ -e runs/robust/m1/model.pt ] || { step "train m1"; $F train --model m1 --data data/broad-100.h5 --out runs/robust/m1 \
    --val-mode sessions --val-sessions 8 --augment photometric --pose-head polar --control-loss 1.0 --control-error r2 \
    --init policies/a1 --lr 1e-4 --threads 2 --epochs-max 2 --no-progress; }
[ -e runs/robust/m2/model.pt ] || { step "train m2"; $F train --model m2 --data data/broad-100.h5 --out runs/robust/m2 \
    --val-mode sessions --val-sessions 8 --augment photometric --init policies/a2 --lr 1e-4 --threads 2 --epochs-max 2 --no-progress; }
# M1 again, from where the first two epochs left it, on 200,000 frames of 400 broad users: the first pass had
# made its range worse at 1-2 m (range R² 0.02 on the standard set) while learning the far heads.
[ -e runs/robust/m1b/model.pt ] || { step "train m1, stage 2"; $F train --model m1 --data data/broad-100.h5 data/broad-300.h5 \
    --out runs/robust/m1b --val-mode sessions --val-sessions 8 --augment photometric --pose-head polar --control-loss 1.0 \
    --control-error r2 --init runs/robust/m1 --lr 1e-4 --size 200000 --threads 2 --epochs-max 1 --no-progress; }
[ -e runs/robust/a1-noview ] || { step "export a1 (no view head)"; $F export runs/robust/m1b --out runs/robust/a1-noview --mirror-average --no-metrics; }
[ -e runs/robust/a1 ] || { step "view head"; $F view-head runs/robust/a1-noview --data data/broad-view-120.h5 --val-users 30 --features bands --out runs/robust/a1 --name a1; }
[ -e runs/robust/a2 ] || { step "export a2"; $F export runs/robust/m2 --out runs/robust/a2 --mirror-average --name a2 --test-data data/test-users.h5; }
[ -e runs/robust/m3/model.pt ] || { step "train m3"; $F train --model m3 --data data/broad-40b.h5 --out runs/robust/m3 \
    --val-mode sessions --val-sessions 6 --pose-from runs/robust/a1 --threads 2 --no-progress; }
[ -e runs/robust/a3 ] || { step "export a3"; $F export --approach A3 --m1 runs/robust/a1 --m3 runs/robust/m3 --out runs/robust/a3 --name a3 --test-data data/test-users.h5; }
step "robustness of the new policies"
$F experiments robustness evaluate --dir data --baseline-data data/broad-100.h5 --policies runs/robust/a1 runs/robust/a2 runs/robust/a3 --out runs/robust/r2-new
step done
