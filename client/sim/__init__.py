"""A simulated tabletop for rise-serve: numpy only, so the closed loop runs the real thin client."""
