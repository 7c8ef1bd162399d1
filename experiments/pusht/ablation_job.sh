#!/usr/bin/env bash
# One departure flag of DP-AG `paper` on Push-T kp, cut to fit a 2-core machine (docs/results.md): the recipe's
# 15-epoch schedule, stopped after its epoch-5 checkpoint, scored on validation seeds 1000-1099 against the same
# epoch-5 checkpoint of dpag_paper_s0 (same learning-rate schedule up to there).
#   experiments/pusht/ablation_job.sh NAME [TRAIN FLAGS...]     (NAME "paper" scores dpag_paper_s0's checkpoint)
set -euo pipefail
name=$1
shift
py=.venv/bin/python
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
if [[ $name == paper ]]; then
    run=runs/pusht_kp/dpag_paper_s0
else
    run=runs/pusht_kp/ablation_${name}_s0
    if [[ ! -f $run/checkpoints/epoch_0005.pt ]]; then
        $py -m training.train --data data/pusht.zarr --out "$run" --recipe pusht_kp --seed 0 --algo dpag \
            --preset paper "$@" &
        pid=$!
        until [[ -f $run/checkpoints/epoch_0005.pt ]] || ! kill -0 $pid 2>/dev/null; do sleep 5; done
        sleep 2
        kill $pid 2>/dev/null || true
        wait $pid 2>/dev/null || true
    fi
    cp "$run/metrics.csv" "results/pusht/runs/ablation_${name}_s0.metrics.csv"
    cp "$run/config.json" "results/pusht/runs/ablation_${name}_s0.config.json"
fi
$py -m training.export "$run" --checkpoint "$run/checkpoints/epoch_0005.pt" --out "models/pusht_kp/ablation_${name}_e5/1" \
    > "models/pusht_kp/ablation_${name}_e5.export.log"
flock results/pusht/.score.lock $py -m sim_robot.score "models/pusht_kp/ablation_${name}_e5/1" --task pusht \
    --seed 1000 --episodes 100 --label "ablation_${name}_e5" --episodes-csv results/pusht/pusht_kp_ablation_episodes.csv
