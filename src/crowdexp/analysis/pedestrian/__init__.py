"""Pedestrian-science validation: PedPy measures of recorded episodes and Weidmann's diagram
(measures), and the checks of ``crowdexp validate`` on trained policies and baselines
(validation)."""
