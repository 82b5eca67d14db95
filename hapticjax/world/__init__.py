"""The simulated world: object sets, MJCF scenes, the taxel model and the MJX glance rollout."""
