"""Stand-ins for hardware: MuJoCo bin world, structured-light sensor, sim, instant (test-double) and replay
drivers, the scripted oracle, the UR emulator, and their config sections and kinds (`sim_drivers.kinds`)."""
