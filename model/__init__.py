"""The DbP network, losses, dataset reader, training, inference, evaluation. Imports torch lazily at module level of submodules only."""
