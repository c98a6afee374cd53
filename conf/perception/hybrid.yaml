# agent perception plus 21 wall/pillar rays over +-80 deg, 16 m
kind: hybrid
