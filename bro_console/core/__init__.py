"""Pure mathematics of the method: SBHM, acquisition, incision, retraction planning, metrics.

Nothing here imports a simulator, robot, UI or does file I/O.
"""
