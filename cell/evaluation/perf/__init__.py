"""Timing benchmarks that print their figures, each run by its thin script in bench/ (`python bench/fk.py`):
FK (`fk`), the controller's overhead and store writes (`loop`), the simulated cell (`sim`), training and
inference (`train`), `cell data export` (`export`), and the real ur_rtde driver against the emulator
(`ur_driver`, bench/bench_ur_driver.py)."""
