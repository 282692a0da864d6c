"""bags: rosbag2 converters for 7-Scenes / RGB-D Scenes v2 / synthetic scenes, bag reading and
live replay, offline and live evaluation of the node, and the one-command demo.

The bag layout (topics, types, frames, stamps) is defined once, in ``bags.convert``, and
documented in docs/bags.md.
"""
