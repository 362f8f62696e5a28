"""The building blocks every package's configuration uses, and nothing else.

- `settings.errors`: `ConfigError`, the one error for a configuration a person must fix. A leaf module
  with no imports at all, so every package (model, drivers, sim_drivers, cell...) may raise it and the
  CLI catches it once, whichever package's settings were bad.
- `settings.base`: the pydantic `Section` base (frozen, unknown keys refused, finite numbers only), the
  bounded number types, safe paths and `Pose`, shared by the driver sections (`drivers.config`,
  `sim_drivers.config`) and the cell's own (`cell.config`, which composes them into one file); a number
  field takes numbers only (`refuse_non_numbers`: no booleans, no strings).
- `settings.yaml_read`: the one bounded reader of every YAML a person writes (configs, item libraries,
  training settings): regular files only, a size limit, no aliases, YAML 1.2's core schema.
- `settings.yaml_edit`: the round-trip editor the bring-up commands write a config with (locked, compared).

This package imports nothing on import (the submodules are imported by name), so `settings.errors` stays
a leaf.
"""
