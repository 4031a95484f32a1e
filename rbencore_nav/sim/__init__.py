"""highway-env closed loop: planners, trajectory tracking, the closed-loop harness and its frame strips."""
