"""State estimation for the flight loop: the delay predictor, and the payload's swing from the IMU."""
