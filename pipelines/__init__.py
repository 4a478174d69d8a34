"""lidpm pipelines: dask stage graphs and the lidpm-data command line (the only place wiring data and model)."""

__version__ = "0.1.0"
