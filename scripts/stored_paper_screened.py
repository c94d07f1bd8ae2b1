"""Usage: python scripts/stored_paper_screened.py OUT. Turn the stored issue-16 paper study (docs/results/paper/steps.csv, code 470735d) into a screened study
folder. Its screen is its own step 0 (every method shares it): a trial is eligible when its stored step 0
left a disc attached. Only trials 0..29 exist, so the screened set is the eligible ones among them."""
import json, sys
from collections import defaultdict
from pathlib import Path
from bro_console.experiments.config import preset, ClassifierSource
from bro_console.experiments.results_io import read_steps_csv, pin_study, save_trial, write_atomic
from bro_console.experiments.trial import TrialResult
from bro_console.experiments.screen import screen_unit, _pin, _entry_path
out = Path(sys.argv[1])
cfg = preset("paper", screen=True)
src = ClassifierSource()
pin_study(out, cfg, src)
_pin(out, cfg, src)
rows = defaultdict(list)
for r in read_steps_csv(Path(__file__).resolve().parents[1] / "docs/results/paper/steps.csv"):
    rows[(r.scene, r.trial, r.method)].append(r)
trials = {}
for s in cfg.scenes:
    trials[s] = []
    for t in range(cfg.trials):
        step0 = sorted(rows[(s, t, "random")], key=lambda r: r.step)[0]
        unit = screen_unit(cfg, s, t)
        write_atomic(_entry_path(out, unit), json.dumps(TrialResult(unit.key, [step0], "ok", "", 0.0).to_json(), allow_nan=False) + "\n")
        if step0.discs_left > 0:
            trials[s].append(t)
for unit in cfg.units(trials):
    rs = sorted(rows[(unit.scene, unit.trial, unit.method)], key=lambda r: r.step)
    save_trial(out, unit, TrialResult(unit.key, rs, "ok", "", 0.0))
write_atomic(out / "screen_trials.json", json.dumps({"screen_folder": str(out.resolve()), "trials": trials,
             "candidates": {s: 30 for s in cfg.scenes}}, indent=1) + "\n")
print({s: len(v) for s, v in trials.items()})
