"""The light library agents use to talk to a tubecast service over zenoh."""

from . import trajectories
from .client import Client
from .config import DEFAULT_ENDPOINT, zenoh_config

__all__ = ["DEFAULT_ENDPOINT", "Client", "trajectories", "zenoh_config"]
