"""Task 1: heterogeneous multi-robot search (quadrotor + ground robot, pymunk)."""
