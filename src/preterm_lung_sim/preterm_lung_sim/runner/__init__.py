"""The patient over time, without ROS (pacing, lockstep, commands, events)."""
