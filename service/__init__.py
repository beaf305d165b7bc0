"""The tubecast predictor: GP tube, collision engine, obstacle store, zenoh server and CLI."""
