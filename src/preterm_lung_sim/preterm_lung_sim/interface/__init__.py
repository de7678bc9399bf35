"""The interface contract and the scenario resolver (no rclpy)."""
