"""The viser operator console: ``Console`` (app.py) serves ``ConsoleView`` steps (view_state.py) to browsers,
draws them (scene.py), gates controls behind the operator token (access.py) and emits ``OperatorCommand``s
(the loop's vocabulary, ``bro_console.loop.commands``) from the operator's panel (panels.py); the controller
(controller.py) sends them through the loop port. ``view_from_record`` (from_record.py) turns a
stored ``StepRecord`` into a view; ``demo_view`` (demo_view.py) makes a synthetic one. Import submodules
directly: this package imports nothing heavy by itself."""
