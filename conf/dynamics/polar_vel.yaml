name: polar_vel
