"""What the console shows, checked without a browser: the live view's step numbering against replay's."""

from __future__ import annotations

import numpy as np

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.replay import stored_step_view
from bro_console.console.scene import SceneOptions
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore


def _plotted(console: Console) -> dict[int, float]:
    """The metrics plot's AUPRC by step, as the status panel holds it."""
    steps, auprc, _entropy = console.status.metrics.data
    return {int(s): float(a) for s, a in zip(steps, auprc)}


def test_live_metrics_put_step_t_at_t_as_replay_does(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="autonomous", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    live = Console(on_command=lambda c: None, port=0, print_url=False, scene_options=SceneOptions(environment_map=None))
    replayed = Console(on_command=lambda c: None, port=0, print_url=False,
                       scene_options=SceneOptions(environment_map=None))
    try:
        controller = ConsoleController(loop, live, store=store)  # not started: the test runs the steps
        live.show(controller.live_view())
        assert _plotted(live) == {}  # the prior is no step's record
        for _ in range(2):
            assert loop.step().record is not None
            view = controller.live_view()
            assert view.step == loop.step_index and view.metrics_step == loop.step_index - 1
            live.show(view)
        records = [store.step(loop.session_id, t) for t in range(2)]
        assert _plotted(live) == {t: records[t].metrics.auprc for t in range(2)}
        sim = loop.driver.world
        for record in records:
            replayed.show(stored_step_view(record, loop.query_points, sim, settings.acquisition, 2))
        assert _plotted(replayed) == _plotted(live)
        np.testing.assert_array_equal(live.status.metrics.data[2], replayed.status.metrics.data[2])  # entropy too
    finally:
        live.stop()
        replayed.stop()
        loop.events.close()
