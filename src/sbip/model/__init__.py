"""What the services share about the robot and the ground: the Pinocchio control model
and terrain planes."""
