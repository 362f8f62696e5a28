"""Stand-ins for hardware: MuJoCo bin world, structured-light sensor, sim/replay drivers, UR emulator."""
