"""Infrastructure shared by every layer: provenance, progress bars, results files, sharding."""
