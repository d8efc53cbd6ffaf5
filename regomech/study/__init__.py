"""What to simulate: the study models, loading, sweeps and identity (pure data: no mesher, plotter or scipy at import)."""
