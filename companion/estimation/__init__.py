"""State estimation for the flight loop: the predictor that carries a delayed state to the moment a setpoint acts."""
