#!/usr/bin/env bash
# The embedded bundles scored once on the final seeds 2050-2099 (issue 35): the default peg_in_hole (whose 80% had
# no per-episode CSV), candy_push (the shipped recipe's final checkpoint) and peg_in_hole_rgb (image DP, training
# seed 0, whose 96% / 94% came from the spent seeds 2000-2049). Today's server and sampler, --pace sync.
set -euo pipefail
py=.venv/bin/python
export OMP_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl}
for model in peg_in_hole candy_push peg_in_hole_rgb; do
    task=${model%_rgb}
    flock results/pusht/.score.lock $py -m sim_robot.score "server/default_models/$model/1" --task "$task" \
        --seed 2050 --episodes 50 --label "embedded_$model" --episodes-csv results/embedded/final_episodes.csv
done
