"""`grass-sim example NAME`: grass_sim beside other programs (a vehicle simulator, ...)."""
