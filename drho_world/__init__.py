"""drho world: the simulated robots, environment, recorder and run tools."""
