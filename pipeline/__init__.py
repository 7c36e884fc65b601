"""Pure analysis functions on numpy arrays; only sweep I/O and model loading touch files."""
