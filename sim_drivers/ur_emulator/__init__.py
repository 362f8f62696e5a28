"""A UR e-Series controller emulator that the unmodified ur_rtde client talks to: RTDE (30004), the
dashboard (29999) and the script port (30003), on loopback only, with a UR5e (or any built-in model)
that follows `kinematics`, a suction tool that touches a simulated world, and fault injection through
its own admin port. Start it with `cell ur-emulator`; modules: protocol (RTDE framing), dashboard,
script (ur_rtde's register command protocol), controller (registers, IO, safety), arm and motion (the
robot), contact (what the cup touches), server (sockets), app (assembly, admin commands)."""
