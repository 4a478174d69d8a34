"""One module per ``lidpm-data`` command; each defines ``register(app)``. Keep top-level imports light."""
