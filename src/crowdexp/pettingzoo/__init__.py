"""PettingZoo adapter: the crowd simulator as PettingZoo environments (``crowd_v0``).

A layer above the simulator (:mod:`crowdexp.sim`) and the pictures (:mod:`crowdexp.viz`, for
``render``); the simulator imports nothing from here.
"""
