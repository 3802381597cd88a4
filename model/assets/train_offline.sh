#!/usr/bin/env bash
# The offline (paper) model that `bodyformer eval --offline-checkpoint` compares with (`make offline-model`):
# the bundled network fine-tuned for the paper's whole-clip masks, every word on its frames (Decision 18),
# with the last bundled stage's losses. Needs the cache and keyword corpus that train_bundled.sh makes
# (`make model`). Every 100 steps it saves runs/offline/last.pt; run it again after an interruption.
set -euo pipefail
cd "$(dirname "$0")/../.."
BF=${BF:-.venv/bin/bodyformer}
STEPS_OFFLINE=${STEPS_OFFLINE:-2000}
CACHE=cache/bandai-voices
KEYWORDS=corpus/bandai-keywords
if [ ! -f $CACHE/meta.json ] || [ ! -f $KEYWORDS/manifest.json ]; then
  echo "no $CACHE or $KEYWORDS: run 'make model' first (it builds the corpus, the cache and the keyword corpus)" >&2
  exit 2
fi
OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} $BF train --data $CACHE --out runs/offline --init model/assets/bodyformer-live.pt \
  --mask offline --stage crossmodal --steps "$STEPS_OFFLINE" --batch-size 16 --seq-frames 120 --save-every 100 \
  --augment 0.5 --lr 3e-4 --warmup 50 --motion-dropout 1 --envelope-weight 0 --lexicon-weight 10 \
  --joint-space within --keyword-weight 10 --keyword-splice 1 --keyword-data $KEYWORDS
echo "offline model: runs/offline/model.pt (bodyformer eval --data corpus/bandai-voices --offline-checkpoint runs/offline/model.pt)"
