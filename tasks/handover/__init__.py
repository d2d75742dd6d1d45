"""Task 2: bimanual handover over box obstacles (two Franka Pandas, robosuite)."""
