"""The light library agents use to talk to a tubecast service over zenoh."""

from .config import DEFAULT_ENDPOINT, zenoh_config

__all__ = ["DEFAULT_ENDPOINT", "zenoh_config"]
