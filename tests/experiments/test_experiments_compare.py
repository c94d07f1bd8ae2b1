"""Paired comparison of two studies (``bro-console experiment --compare A B``): a study against a rerun
of itself agrees everywhere; one with another setting is named and paired trial by trial."""

from dataclasses import replace

import pytest

from bro_console.cli import main
from bro_console.experiments.compare import comparison_report, q_star_agreement
from bro_console.experiments.runner import folder_study, run_experiment


def test_a_study_compared_with_its_rerun_agrees_and_another_setting_is_named(tmp_path, tiny_config, untrained,
                                                                           units_in_this_process, capsys):
    config = replace(tiny_config, trials=1, methods=("ei",), noise_study=False)
    for name, study in (("a", config), ("b", config), ("c", replace(config, em_iterations=2))):
        run_experiment(study, tmp_path / name, untrained, workers=1, progress=False)
    a, b = folder_study(config, tmp_path / "a"), folder_study(config, tmp_path / "b")
    same = q_star_agreement(a, b, config.scenes[0], "ei")
    running = int((a.step_matrix(config.scenes[0], "ei", "q_star") >= 0).sum())
    assert (same.trials, same.first_same, same.identical_runs) == (1, 1, 1)
    assert same.steps_same == same.steps_compared == running > 0
    text = comparison_report(tmp_path / "a", tmp_path / "b")
    assert "Settings that differ (A vs B): none." in text and "| ei | mean_auprc | 1 | 0.000 (n = 1) |" in text
    other = comparison_report(tmp_path / "c", tmp_path / "a")
    assert "em_iterations 2 vs 20" in other and "incision_accuracy_any_disc" in other
    run_experiment(replace(config, seed=1), tmp_path / "d", untrained, workers=1, progress=False)
    with pytest.raises(ValueError, match="master seed"):
        comparison_report(tmp_path / "d", tmp_path / "a")
    # the command prints the same report (``python -m bro_console.cli experiment`` runs in test_experiments_cli)
    capsys.readouterr()
    assert main(["experiment", "--compare", str(tmp_path / "c"), str(tmp_path / "a")]) == 0
    done = capsys.readouterr()
    assert done.out == other
    assert main(["experiment", "--compare", str(tmp_path / "x"), str(tmp_path / "a")]) == 2
    missing = capsys.readouterr()
    assert missing.out == "" and "no study" in missing.err
