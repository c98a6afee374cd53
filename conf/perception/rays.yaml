# 21 rays over +-90 deg, 4 m, hitting walls, pillars and agents; last 4 decisions stacked
kind: rays
