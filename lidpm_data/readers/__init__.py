"""Drives: the readers of the datasets a store is built from."""
