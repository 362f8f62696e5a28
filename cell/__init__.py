"""The cell controller: pick loop, grasp policy, dataset store, retraining, daemon and operator CLI."""

__version__ = "0.1.0"
