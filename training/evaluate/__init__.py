"""DP vs DP-AG on the simulated UR5: collect, train, export, serve, evaluate in closed loop, tabulate, plot.

    python -m training.evaluate --tasks painting,candy_push,peg_in_hole,candy_push_dynamic --seeds 3 \\
                                --episodes 50 --out results/          # the full protocol
    python -m training.evaluate --quick --out results/quick            # the reduced protocol (< 20 min, 2 cores)

The package: ``stats`` (aggregation, tables, CSVs, verdicts), ``plots`` (the PNGs), ``workspace`` (OUT's layout,
the subprocess steps, the CLI), ``__main__`` (``python -m training.evaluate``).

Diffusion Policy's "workspace" pattern: every part runs through its own CLI as a subprocess, so this module
imports nothing from sim_robot/ or client/, and from server/ only the launcher (``server.launch``, standard library):

1. ``python -m sim_robot.collect`` per task (scripted-expert demonstrations, OUT/data/TASK.zarr);
2. per task, method and training seed ``python -m training.train`` (OUT/runs/TASK/VARIANT/sSEED), DP and DP-AG
   with identical data, seeds, architecture, optimiser and epochs (only ``--algo`` and the DP-AG loss
   settings of an ablation differ);
3. ``python -m training.export`` (OUT/models/NAME/1);
4. ``uvicorn server.app:app`` on 127.0.0.1 serving that one bundle (ready when ``/readyz`` answers 200), and
   ``python -m sim_robot.run --pace sync --json`` (OUT/evals/NAME.json): every checkpoint is evaluated through
   the served ONNX bundle, on the same episode seeds for every checkpoint;
5. OUT/results.md and results.csv (mean +- sample std over training seeds of success, average jerk, IoU, time to
   complete, final validation action MSE and epochs to a fixed validation MSE), runs.csv (one row per run),
   and PNGs: success_jerk.png, val_mse.png (validation action MSE against epoch, the paper's convergence plot),
   trajectories.png (end-effector paths of DP and DP-AG side by side), ablation.png.

Ablations (on --ablation-task, DP-AG with one setting changed from gamma 1, tau 0.8, lambda_KL 1,
lambda_cont 1, lambda_LH 0, preset paper): gamma {0, 0.5, 2, 5}, tau {0.2, 1.5}, lambda_KL {0, 10}, likelihood
instead of (lambda_cont 0, lambda_LH 1) and beside (lambda_LH 1) the contrastive loss, and the reference preset.

Resuming: everything found finished in OUT is reused (demos, runs, bundles, evaluations); an interrupted
training continues with ``--resume``. Settings are recorded in OUT/plan.json; a second call with different
training settings refuses to mix them in one OUT.
"""
