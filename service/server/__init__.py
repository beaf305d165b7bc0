"""The zenoh server: a thin layer over ``Predictor`` (docs/protocol.md).

``lifecycle`` starts and stops it and holds the route table; ``lanes`` admits
queries and answers them on worker threads; ``handlers`` turns each query into
replies (``selectors`` reads its parameters, ``itemwise`` ingests a partly bad
request); ``sync`` merges the peers' state; ``puts`` applies observation and
intention puts; ``maintenance`` runs the TTL, refit and calibration loops.
"""

from .config import COUNTERS, VERSION, ServerConfig
from .lanes import Lanes
from .lifecycle import Server
from .routes import Route

__all__ = ["COUNTERS", "VERSION", "Lanes", "Route", "Server", "ServerConfig"]
