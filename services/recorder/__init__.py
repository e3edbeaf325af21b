"""The MCAP recorder: a pure core (sample -> MCAP records) and a thin Zenoh node."""
