"""The simulator service: a pymunk world with a Festo Robotino 4 (core), and its Zenoh node."""
