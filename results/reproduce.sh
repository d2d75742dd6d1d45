#!/usr/bin/env bash
# Regenerates results/: the evaluation tables, panels b–e and the training curves of panel c.
#
#   bash results/reproduce.sh            # the grid of results/README.md (about 7 h on a 2-core machine)
#   FULL=1 bash results/reproduce.sh     # the paper's protocol: 5 seeds × 100 episodes, every method
#
# Every command resumes where it stopped when run again. Output goes to runs/results (tables,
# training runs) and results/ (figures, results.md).
set -euo pipefail
OUT=${OUT:-runs/results}
if [[ "${FULL:-0}" == 1 ]]; then
  SEARCH=(--seeds 5 --episodes 100); PLATE=("${SEARCH[@]}"); HANDOVER=("${SEARCH[@]}")
else
  SEARCH=(--methods ld,rl,aicon,tsp-optimum,max-grad,mlp,rnn,mamba,transformer --seeds 5 --episodes 20
          --sweep-methods aicon,tsp-optimum,rl --sweep-episodes 1)
  PLATE=(--methods ld,rl,aicon,knn,expert,mlp,rnn,mamba,transformer --seeds 5 --episodes 20
         --sweep-methods ld,rl,expert --sweep-episodes 1)
  HANDOVER=(--methods ld,rl,aicon,expert,mlp,rnn,mamba,transformer --seeds 5 --episodes 20
            --sweep-methods ld,rl --sweep-episodes 1)
fi

# panel c: training curves (the shipped models in tasks/*/models were trained with these commands)
# search rl: PPO from fresh weights (the paper's RL), on the modulator with the steepest-path prior;
# search ld: the same PPO with the TSP expert's bonus in the reward (the paper's LD); 12 iterations each;
# search end-to-end: direct-action PPO, 10 iterations (8k steps, under a minute each);
# pressure-plate rl: PPO started from the shipped LD modulator (RL fine-tuning from demonstrations),
# because from fresh weights it solved nothing here (results/README.md)
wtfg train search --method ld --seed 0 --out "$OUT/train/search/ld"
wtfg train search --method rl --seed 0 --out "$OUT/train/search/rl"
for m in mlp rnn mamba transformer; do
  wtfg train search --method "$m" --seed 0 --out "$OUT/train/search/$m"
done
wtfg train pressure-plate --method ld --seed 0 --out "$OUT/train/pressure-plate/ld"
wtfg train pressure-plate --method rl --seed 0 --iterations 16 --init tasks/pressure_plate/models/ld.pt \
  --out "$OUT/train/pressure-plate/rl"
for m in mlp rnn mamba transformer; do
  wtfg train pressure-plate --method "$m" --seed 0 --out "$OUT/train/pressure-plate/$m"
done
wtfg train handover --method ld --seed 0 --out "$OUT/train/handover/ld"
# handover rl: MaskablePPO on the joint selector, started from one fitted to the shipped LD selector's decisions
# (from fresh weights it stayed at AICON's level within 26k steps; results/README.md)
wtfg train handover --method rl --seed 0 --init tasks/handover/models/ld.pt --critic-warmup 2 --policy-lr 1e-4 \
  --out "$OUT/train/handover/rl"
# handover end-to-end: direct-action PPO with the rl's settings and iterations (60k steps, ~20 min each)
for m in mlp rnn mamba transformer; do
  wtfg train handover --method "$m" --seed 0 --out "$OUT/train/handover/$m"
done

# panels b, d, e
wtfg eval search "${SEARCH[@]}" --out "$OUT/search"
wtfg eval pressure-plate "${PLATE[@]}" --out "$OUT/pressure-plate"
wtfg eval handover "${HANDOVER[@]}" --out "$OUT/handover"

wtfg figures "$OUT" --out results

# the tsp-planner and seen-oracle rows of results/README.md (outside $OUT, so the figures do not pick them up)
if [[ "${FULL:-0}" != 1 ]]; then
  wtfg eval search --methods tsp-planner,seen-oracle --seeds 5 --episodes 20 --no-sweeps --out "${OUT}-extra/search"
fi

