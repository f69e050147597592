"""DARC <-> ROS 2 bridge over rmw_zenoh (no ROS install): see ``docs/BRIDGE.md``."""
