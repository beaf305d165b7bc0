"""``tubecast view``: a live web page of what the replicas believe (docs/cli.md#view).

``watch`` polls the replicas over zenoh like any client and keeps one JSON
snapshot (tubes sampled over a horizon, calibration pools); ``web`` serves the
page and pushes each new snapshot to it as a server-sent event; ``page`` is
the page itself.
"""
