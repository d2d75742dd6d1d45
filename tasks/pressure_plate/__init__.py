"""Task 3: the multi-robot pressure-plate puzzle (ground robots + quadrotor, pymunk)."""
