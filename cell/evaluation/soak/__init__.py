"""Soaks that count what was lost, each run by its thin script in bench/: kill -9 of the daemon, of
`cell data recover` and during a reset (`kill`, bench/soak_kill.py), and `cell run` through ur_rtde and the
strict UR emulator with faults injected (`ur`, bench/ur_soak.py)."""
