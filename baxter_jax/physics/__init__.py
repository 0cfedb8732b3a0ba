"""The arm's physics: the MJCF model, S-curve trajectories, inverse-dynamics backends, time loop."""
