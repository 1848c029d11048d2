"""Training the NFR model: configuration, the loop, the basis objective, distributed helpers."""
