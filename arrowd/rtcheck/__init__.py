"""Is this machine ready to hold the cycle: the readiness report (``arrowd --rt-check``, and one
WARNING per problem at the daemon's start-up with real-time pacing) and the latency test
(``arrowd latency-test``).  docs/cell-pc.md is the guide.

``view`` reads the system's files under a root directory, ``checks`` judges them against what the
configuration asks, ``report`` prints the findings, ``latency`` runs the daemon's pacer with an
empty cycle and ``figures`` turns its wake-ups into percentiles and a verdict.
"""
