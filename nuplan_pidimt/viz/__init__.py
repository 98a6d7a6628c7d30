"""Pictures of simulated scenarios (`pidimt render`) and control plots (`pidimt plot control`)."""
