#!/usr/bin/env bash
# Round 2 of the robustness recipe (docs/learning.md, "Robustness"): the first round's fine-tunes on broad data
# alone lost precision at 1-2 m (the standard set's ax and wz fell below the paper's), so M2 starts again
# from the shipped weights on a mix of default-condition and broad users. Resumable like the first round.
set -euo pipefail
F=.venv/bin/follower
step() { echo "== $(date -u +%H:%M:%S) $*"; }
[ -e data/std-100.h5 ] || { step "acquire std-100"; $F sim acquire --users 100 --minutes 0.75 --seed 37 --test-sessions 0 --workers 2 --no-progress --out data/std-100.h5; }
[ -e runs/robust/m2-mix/model.pt ] || { step "train m2 on the mix"; $F train --model m2 --data data/std-100.h5 data/broad-100.h5 data/broad-300.h5 \
    --out runs/robust/m2-mix --val-mode sessions --val-sessions 8 --augment photometric --init policies/a2 --lr 1e-4 --size 240000 \
    --threads 2 --epochs-max 1 --no-progress; }
[ -e runs/robust/a2-mix ] || { step "export a2"; $F export runs/robust/m2-mix --out runs/robust/a2-mix --mirror-average --name a2 --test-data data/test-users.h5; }
step "robustness of a2-mix"
$F experiments robustness evaluate --dir data --baseline-data data/broad-100.h5 --sets far crowd dark look-away --policies runs/robust/a2-mix --out runs/robust/r2-a2-mix
step done
