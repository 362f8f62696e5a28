"""The DbP network, losses, dataset reader, training, inference, and the metrics, statistics and sensor
baselines that training and the benchmark share (the benchmark and its reports: cell.evaluation).

`import model` stays light (no torch); `model.predict` and `model.Predictor` load `model.inference` on
first use. Submodules: network, losses, data, train (with train_args, distributed, progress), registry,
inference, metrics, stats, baselines, io, config, synthetic, export.
"""

_LAZY = {"Predictor": "model.inference", "predict": "model.inference"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(_LAZY[name])
        return getattr(mod, name)
    raise AttributeError(f"module 'model' has no attribute {name!r}")
