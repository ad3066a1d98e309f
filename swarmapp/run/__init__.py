"""``swarmloc run``: both processes as children, their signals and their summary."""
