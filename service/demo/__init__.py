"""``tubecast demo``: the paper's two scenarios (section V), end to end over zenoh."""
