"""Closed-loop evaluation: task files (``tasks``), the ``vfmpc eval`` harness (``harness``),
the report (``report``) and the generator of the built-in suites (``make_suites``)."""
