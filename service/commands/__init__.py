"""The ``tubecast`` commands, one module each; ``tubecast.service.cli`` parses and dispatches.

``serve`` runs a replica (``cpu_latency`` holds the CPUs' wake-up latency for it),
``queries`` sends ``check``, ``ingest`` and ``status`` through the client, ``fit``
fits θ to a recording, ``router`` runs a zenoh router in Python, and ``signals``
waits for SIGTERM/SIGINT in a process whose other threads belong to zenoh.
"""
