"""The console's operating rules, as numbers (``serve --min-dwell``, ``--stall-steps``); nothing heavy is
imported here, so the command line can show them."""

MIN_DWELL_S = 1.0
"""How long a tab must have shown a proposal before it may approve or skip it (Approve counts down)."""

STALL_STEPS = 3
"""After this many steps in a row that cut nothing the console says the dissection is not progressing."""
