"""The numerical core: GP tube and collision engine. Imports neither zenoh nor the store."""
