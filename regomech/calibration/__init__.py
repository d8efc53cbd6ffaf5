"""The loop with measured data: measurements, effects, the model study, DEM evaluation,
comparison, surrogate, criteria, procedure and report."""
