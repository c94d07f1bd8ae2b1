"""The paper's simulation study at scale (issue 7): paired (scene, trial, method) dissections run headless
on a process pool or Ray, resumable, merged into ``steps.csv`` with figures and a markdown report.

Entry points: :func:`bro_console.experiments.runner.run_experiment` and ``bro-console experiment``.
"""
