#!/usr/bin/env bash
# One Push-T kp run of the comparison (docs/results.md, "Push-T and Dynamic Push-T"): train, export, score.
#   experiments/pusht/kp_job.sh LABEL SEED SCORE [TRAIN FLAGS...]
# LABEL: dp | dpag_paper | dpag_reference | an ablation's name; SEED: the training seed; SCORE: "final" scores the
# last checkpoint on the validation seeds 1000-1099 and then once on the final seeds 2050-2099, "validation" on the
# validation seeds only. The checkpoint rule, fixed before any run: the last checkpoint (the recipe's epoch 15).
set -euo pipefail
label=$1 seed=$2 score=$3
shift 3
name=${label}_s${seed}
run=runs/pusht_kp/$name
out=results/pusht/runs
py=.venv/bin/python
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$out"
resume=()
[[ -f $run/checkpoints/latest.pt ]] && resume=(--resume)
$py -m training.train --data data/pusht.zarr --out "$run" --recipe pusht_kp --seed "$seed" "${resume[@]}" "$@"
$py -m training.export "$run" --out "models/pusht_kp/$name/1" > "$run/export.log"
cp "$run/config.json" "$out/$name.config.json"
cp "$run/metrics.csv" "$out/$name.metrics.csv"
cp "models/pusht_kp/$name/1/model.json" "$out/$name.model.json"
cp "$run/loss_curve.png" "$out/${name}_loss_curve.png"
if [[ $seed == 0 ]]; then  # the learning curve: every checkpoint on validation seeds 1000-1019
    flock results/pusht/.score.lock $py -m training.learning_curve "$run" --task pusht --episodes 20 --seed 1000 \
        --name "pusht_kp_$name" --out results/learning_curves
fi
flock results/pusht/.score.lock $py -m sim_robot.score "models/pusht_kp/$name/1" --task pusht --seed 1000 \
    --episodes 100 --label "$name" --episodes-csv results/pusht/pusht_kp_validation_episodes.csv
if [[ $score == final ]]; then
    flock results/pusht/.score.lock $py -m sim_robot.score "models/pusht_kp/$name/1" --task pusht --seed 2050 \
        --episodes 50 --label "$name" --episodes-csv results/pusht/pusht_kp_episodes.csv
fi
