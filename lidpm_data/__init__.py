"""lidpm datasets: formats, geometry ops, sensors, store, metrics."""
