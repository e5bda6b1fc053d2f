"""Evaluation (paper section 4; issue 4): metrics, planners, rollouts, offline evaluation, report.

    navwm.eval.metrics    ATE, RPE, AOE, MAOE, APD, PSNR, SSIM, SR (pure functions)
    navwm.eval.planner    visual-foresight planner, CEM planner, raw-sampling policies
    navwm.eval.rollout    imagined / closed-loop / replay image-goal episodes, stepping API
    navwm.eval.episodes   the fixed, committed episode list
    navwm.eval.offline    predictions to npz, metrics from npz
    navwm.eval.report     `navwm-eval`: the whole suite -> a report folder

Nothing is imported here, so `import navwm.eval.metrics` stays light.
"""
